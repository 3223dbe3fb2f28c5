"""How far each arm gets under a coffee/grasp_lift policy: to tell where a stage-1 run is stuck.

    python tools/grasp_lift_arms.py RUN_DIR_OR_CHECKPOINT [--envs 64] [--steps 600] [--seed 123]

Runs the policy as `mixline eval` does (deterministic, the wait rule as trained, the env config it
was trained with, from the home pose) and prints, per arm:
- how far its TCP frame starts from the grasp frame at the home pose;
- its closest approach to its grasp site per env (median and 10-90% range), with the angles
  between the TCP's finger and approach axes and the grasp frame's at that moment;
- the share of envs whose pads ever got around the object (`around` = 1.5, when the auto gripper
  closes), that ever held it, and the median highest lift;
and which object ended each failed episode (an object 1 cm below rest just before the reset).
"""
from __future__ import annotations

import argparse
import math

import torch


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("checkpoint")
    ap.add_argument("--envs", type=int, default=64)
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--seed", type=int, default=123)
    args = ap.parse_args()

    from mixline.tasks.coffee import rewards
    from mixline.train.actor import LoadedPolicy
    from mixline.train.runner import make_train_env

    lp = LoadedPolicy(args.checkpoint)
    import dataclasses
    cfg = dataclasses.replace(lp.cfg, env={k: v for k, v in lp.cfg.env.items()
                                           if k not in ("state_bank", "state_bank_fraction")})  # home starts
    env = make_train_env(cfg, num_envs=args.envs, seed=args.seed)
    actor = lp.actor(env)
    env.reset()
    home = torch.rad2deg(rewards._axis_angles(env.task.state()))  # (N, 2 arms, (finger, approach))
    print("at the home pose (median over envs), degrees off the grasp frame (finger, approach axis):",
          {arm: [round(x, 1) for x in home[:, k].median(0).values.tolist()] for k, arm in enumerate(("spoon", "cup"))})
    n = args.envs
    closest = torch.full((n, 2), math.inf, dtype=torch.float64)
    angles_at_closest = torch.zeros(n, 2, 2, dtype=torch.float64)  # (finger axis, approach axis), degrees
    around = torch.zeros(n, 2, dtype=torch.bool)
    held = torch.zeros(n, 2, dtype=torch.bool)
    top = torch.zeros(n, 2, dtype=torch.float64)
    low = torch.zeros(n, 2, dtype=torch.float64)  # lowest object height in the running episode
    ended = {"episodes": 0, "failed": 0, "spoon low": 0, "cup low": 0}
    for name in env.task.failures(env.task.state()):
        ended[name] = 0
    for _ in range(args.steps):
        env.step(actor.act())
        info = env.last_info
        done, failed = info["done"], info["failure"] & info["done"]
        ended["episodes"] += int(done.sum())
        ended["failed"] += int(failed.sum())
        for name in list(ended)[4:]:
            ended[name] += int((info[f"failure/{name}"] & done).sum())
        ended["spoon low"] += int((failed & (low[:, 0] < -0.01)).sum())
        ended["cup low"] += int((failed & (low[:, 1] < -0.01)).sum())
        st = env.task.state()  # after the auto-reset: rows of `done` are new episodes
        deg = torch.rad2deg(rewards._axis_angles(st))
        d = st.grip_distance
        nearer = (d < closest) & ~done[:, None]
        closest = torch.where(nearer, d, closest)
        angles_at_closest = torch.where(nearer[..., None], deg, angles_at_closest)
        live = ~done[:, None]
        around |= (rewards.around(st) >= 1.5) & live
        held |= st.held & live
        top = torch.maximum(top, torch.where(live, st.obj_height, 0.0))
        low = torch.where(done[:, None], 0.0, torch.minimum(low, st.obj_height))
    q = torch.tensor([0.1, 0.5, 0.9], dtype=torch.float64)
    for arm, name in enumerate(("spoon", "cup")):
        lo, med, hi = closest[:, arm].quantile(q).tolist()
        fa, ap_ = angles_at_closest[:, arm].median(0).values.tolist()
        print(f"{name} arm: closest approach median {100 * med:.1f} cm (10-90%: {100 * lo:.1f}-{100 * hi:.1f}); "
              f"at it, finger axis {fa:.0f} deg and approach axis {ap_:.0f} deg off the grasp frame (medians); "
              f"pads around: {around[:, arm].double().mean():.0%} of envs, held: {held[:, arm].double().mean():.0%}, "
              f"median highest lift {100 * top[:, arm].median():.1f} cm")
    print("episodes ended:", ", ".join(f"{k} {v}" for k, v in ended.items()))


if __name__ == "__main__":
    main()
