"""Record, or compare, a fixed coffee/grasp_lift trajectory: to tell where two code versions part.

    python tools/record_trajectory.py --out head.npz
    PYTHONPATH=/path/to/other/checkout/src python tools/record_trajectory.py --out old.npz
    python tools/record_trajectory.py --compare head.npz old.npz

16 envs, seed 0, the stage-1 cpu preset's env config (auto gripper with hold, per-arm rewards),
120 steps alternating the shipped stage-1 policy's action and a random one (seed 0). Records, per
step, the reward, the per-arm reward, the observation and done. `--compare` prints the first step
where they differ (by more than 1e-6) and in which envs and observation entries.
"""
from __future__ import annotations

import argparse

import numpy as np
import torch

POLICY = "checkpoints/grasp_lift/policy_checkpoint.pt"
ENV = dict(gripper="auto", truncate_on_success=True, w_grasp_pose=4.0, w_lift=10.0, auto_hold=True,
           group_rewards=True)


def record(out: str, env_overrides: dict, steps: int = 120, n: int = 16) -> None:
    import mixline
    from mixline.train.actor import load_policy
    env = mixline.make_env("coffee/grasp_lift", n, seed=0, num_threads=1, **{**ENV, **env_overrides})
    policy, _, _ = load_policy(POLICY)
    g = torch.Generator().manual_seed(0)
    obs = env.reset()
    rec = {k: [] for k in ("reward", "group_reward", "obs", "done")}
    for t in range(steps):
        with torch.no_grad():
            a = policy(obs) if t % 2 == 0 else torch.rand((n, env.action_dim), generator=g) * 2 - 1
        obs, r, _, _, info = env.step(a.clamp(-1, 1))
        for k, v in (("reward", r), ("group_reward", info["group_reward"]), ("obs", obs), ("done", info["done"])):
            rec[k].append(v.numpy().copy())
    np.savez(out, **{k: np.stack(v) for k, v in rec.items()})
    print(f"saved {out} ({mixline.__file__})")


def compare(a_path: str, b_path: str) -> None:
    a, b = np.load(a_path), np.load(b_path)
    first = {}
    for k in a.files:
        d = np.abs(a[k].astype(float) - b[k].astype(float)).reshape(len(a[k]), -1).max(1)
        bad = np.nonzero(d > 1e-6)[0]
        first[k] = int(bad[0]) if len(bad) else None
        print(f"{k:13s} first step differing: {first[k]}")
    t = first["obs"]
    if t is not None:
        d = np.abs(a["obs"][t] - b["obs"][t])
        envs = np.nonzero(d.max(1) > 1e-6)[0]
        print(f"step {t}: envs {envs.tolist()}; obs entries of env {envs[0]}: "
              f"{np.nonzero(d[envs[0]] > 1e-6)[0].tolist()}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out")
    ap.add_argument("--compare", nargs=2, metavar=("A", "B"))
    ap.add_argument("--env", action="append", default=[], metavar="KEY=VALUE",
                    help="env override for --out, e.g. hold_radius=0 (a float)")
    args = ap.parse_args()
    if args.compare:
        compare(*args.compare)
    elif args.out:
        record(args.out, {k: float(v) for k, v in (kv.split("=", 1) for kv in args.env)})
    else:
        ap.error("give --out FILE or --compare A B")


if __name__ == "__main__":
    main()
