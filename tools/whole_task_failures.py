"""How a whole-task policy fails: per failed episode of coffee/full, the stage it failed in, how
many steps into that stage, which object left the hand first and how (the TCP-to-grasp-site
distance and finger contacts before it left), and the contact forces in the steps before
(spoon on cup, each arm on the other arm's object, arm on arm). An offline policy (BC, IQL, CQL)
or, with --chain, the stage policies chained as in `mixline collect`.

    python tools/whole_task_failures.py OFFLINE_RUN [--episodes 128] [--seed 1001] [--json OUT]
    python tools/whole_task_failures.py --chain RECIPE_RUN [--noise-scale 0.3] ...
"""
from __future__ import annotations

import argparse
import json
from collections import Counter
from pathlib import Path

import numpy as np
import torch

from mixline.data.collect import STAGES, StageChain
from mixline.envs.registry import make_env
from mixline.train.actor import LoadedPolicy
from mixline.train.provenance import current
from mixline.workflows.evaluate import eval_env_config

WINDOW = 30  # steps of history kept per env


def trace_fields(task) -> dict:
    st = task.state()
    hand = task.in_hand(st)
    return {"stage": task.progress.stage_reached.clamp(max=3).double(),
            "in_hand_spoon": hand[:, 0].double(), "in_hand_cup": hand[:, 1].double(),
            "contact_spoon": st.finger_contact[:, 0].all(-1).double(),
            "contact_cup": st.finger_contact[:, 1].all(-1).double(),
            "grip_dist_spoon": st.grip_distance[:, 0], "grip_dist_cup": st.grip_distance[:, 1],
            "spoon_cup_force": st.spoon_cup_force, "arm_arm_force": st.arm_arm_force,
            "spoon_arm_on_cup": st.arm_other_object_force[:, 0], "cup_arm_on_spoon": st.arm_other_object_force[:, 1],
            "arm_clearance": st.arm_clearance,
            "squeeze_spoon": st.finger_force[:, 0].amin(-1), "squeeze_cup": st.finger_force[:, 1].amin(-1),
            "fingers_spoon": st.q[:, 7:9].sum(-1), "fingers_cup": st.q[:, 16:18].sum(-1)}


def describe(hist: list[dict], failure: str) -> dict:
    """One failed episode from its last WINDOW steps (oldest first)."""
    keys = hist[-1].keys()
    h = {k: np.array([s[k] for s in hist]) for k in keys}
    stage = int(h["stage"][-1])
    out = {"failure": failure, "stage": STAGES[min(stage, 2)], "steps_in_stage": int(h["steps_in_stage"][-1]),
           "max_forces": {k: round(float(h[k].max()), 1) for k in
                          ("spoon_cup_force", "arm_arm_force", "spoon_arm_on_cup", "cup_arm_on_spoon")},
           "min_arm_clearance": round(float(h["arm_clearance"].min()), 4)}
    first = {}
    for obj in ("spoon", "cup"):
        lost = np.flatnonzero(h[f"in_hand_{obj}"] < 0.5)
        if len(lost):
            i = int(lost[0])
            first[obj] = {"steps_before_end": len(hist) - i,
                          "grip_dist_before": [round(float(x), 4) for x in h[f"grip_dist_{obj}"][max(0, i - 5): i + 1]],
                          "contact_before": [int(x) for x in h[f"contact_{obj}"][max(0, i - 5): i + 1]],
                          "squeeze_before": [round(float(x), 1) for x in h[f"squeeze_{obj}"][max(0, i - 5): i + 1]],
                          "finger_gap_before": [round(float(x), 4) for x in h[f"fingers_{obj}"][max(0, i - 5): i + 1]]}
    out["lost_first"] = min(first, key=lambda o: -first[o]["steps_before_end"]) if first else None
    out["lost"] = first
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("policy", nargs="?", help="an offline run folder or checkpoint")
    ap.add_argument("--chain", default=None, help="a `mixline run` folder: its three stage policies, chained")
    ap.add_argument("--noise-scale", type=float, default=0.0, help="--chain: the policies' own noise times this")
    ap.add_argument("--episodes", type=int, default=128)
    ap.add_argument("--num-envs", type=int, default=64)
    ap.add_argument("--seed", type=int, default=1001)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    if (args.policy is None) == (args.chain is None):
        ap.error("give an offline policy or --chain RUN, not both")
    torch.set_num_threads(1)
    gen = torch.Generator().manual_seed(args.seed)
    if args.chain:
        loaded = [LoadedPolicy(Path(args.chain) / "train" / s) for s in STAGES]
        env_kw = eval_env_config(loaded[0], "coffee/full", {"observe_stage": True}, None)
    else:
        loaded = [LoadedPolicy(args.policy)]
        env_kw = eval_env_config(loaded[0], "coffee/full", {}, None)
    env_kw.update(truncate_on_success=True, terminate_on_success=False, compiled=False)  # no compile wait
    env = make_env("coffee/full", num_envs=args.num_envs, seed=args.seed, **env_kw)
    actors = [lp.actor(env, noise_scale=args.noise_scale, generator=gen) for lp in loaded]
    actor = StageChain(env, actors) if args.chain else actors[0]
    n = env.num_envs
    hist: list[list[dict]] = [[] for _ in range(n)]
    in_stage, last_stage = np.zeros(n, np.int64), np.zeros(n)
    episodes, failed = [], []
    env.reset()
    fail_names = None
    while len(episodes) < args.episodes:
        fields = {k: v.cpu().numpy() for k, v in trace_fields(env.task).items()}
        in_stage = np.where(fields["stage"] == last_stage, in_stage + 1, 0)
        last_stage = fields["stage"]
        fields["steps_in_stage"] = in_stage
        for i in range(n):
            hist[i].append({k: float(v[i]) for k, v in fields.items()})
            del hist[i][:-WINDOW]
        _, _, _, _, info = env.step(actor.act())
        if "episode" not in info:
            continue
        fail_names = fail_names or [k for k in info if k.startswith("failure/")]
        ep = info["episode"]
        for k, i in enumerate(ep["env_ids"].tolist()):
            ok = bool(ep["success"][k])
            why = [f.split("/", 1)[1] for f in fail_names if bool(info[f][i])]
            episodes.append(ok)
            if not ok:
                failed.append(describe(hist[i], why[0] if why else "timeout"))
            hist[i] = []
    env.close()
    summary = {"written_by": current(), "policy": args.policy or f"chain:{args.chain}",
               "noise_scale": args.noise_scale, "seed": args.seed,
               "episodes": len(episodes), "success": sum(episodes) / len(episodes),
               "failures": dict(Counter(f"{f['stage']}/{f['failure']}" for f in failed)),
               "lost_first": dict(Counter(f"{f['stage']}/{f['lost_first']}" for f in failed if f["lost_first"])),
               "median_steps_in_stage": float(np.median([f["steps_in_stage"] for f in failed])) if failed else None,
               "episodes_failed": failed}
    print(json.dumps({k: v for k, v in summary.items() if k not in ("episodes_failed", "written_by")}, indent=1))
    if args.json:
        Path(args.json).write_text(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
