"""Where an offline policy leaves its data, and what its Q ranks high: on transitions
of the dataset, per stage, the policy's deterministic action against the data's (the runner's
`diagnostics`: action RMS, Q of the data's, the policy's and random actions, how often the policy's
action is ranked above the data's, the success AUC), the RMS of the arm-joint and finger dims apart,
and the Monte-Carlo discounted returns to set Q of the data's actions against; for IQL its
advantages' spread, largest weight, the weights' effective batch fraction (ESS / n), the ROC AUC with
which the advantages rank the actions of successful episodes above those of failed ones, and the
share of the weights' mass on successful episodes' transitions (filtered BC puts all of it there;
uniform weights, BC, put their share of the transitions). A BC run:
the action distances only (it has no critic).

    python tools/offline_diag.py OFFLINE_RUN [--dataset DIR] [--samples 4096] [--seed 0]
"""
from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from mixline.algos.cql import advantage_weights, make_offline_algo
from mixline.data.dataset import dataset_meta, load_flat, open_dataset
from mixline.train.offline import OfflineConfig, diagnostics, learned_rewards, load_offline, roc_auc


def discounted_returns(flat: dict, gamma: float) -> np.ndarray:
    """Per transition the discounted sum of the rewards to its episode's end (no bootstrap)."""
    out = np.zeros(len(flat["rewards"]), np.float64)
    acc = 0.0
    for i in range(len(out) - 1, -1, -1):
        last = i == len(out) - 1 or flat["episode"][i + 1] != flat["episode"][i]
        acc = flat["rewards"][i] + (0.0 if last else gamma * acc)
        out[i] = acc
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run")
    ap.add_argument("--dataset", default=None, help="default: the run's own")
    ap.add_argument("--samples", type=int, default=4096)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(1)
    ckpt = load_offline(args.run)
    cfg = OfflineConfig.from_dict(ckpt["config"])
    spec = ckpt["model_spec"]
    algo = make_offline_algo(cfg.cql, spec["obs_dim"], spec["action_dim"])
    algo.load_state_dict(ckpt["algo"])
    path = args.dataset or cfg.dataset
    flat = load_flat(path)
    flat = learned_rewards(flat, dataset_meta(open_dataset(path)), cfg.cql)
    ret = discounted_returns(flat, cfg.cql.gamma) * cfg.cql.reward_scale
    rng = np.random.default_rng(args.seed)
    idx = rng.choice(len(flat["actions"]), size=min(args.samples, len(flat["actions"])), replace=False)
    batch = {"observations": torch.as_tensor(flat["observations"][idx]),
             "actions": torch.as_tensor(flat["actions"][idx]), "success": torch.as_tensor(flat["success"][idx])}
    with torch.no_grad():
        err = (algo.actor(batch["observations"]) - batch["actions"]).numpy()
    adv = algo.advantages(batch["observations"], batch["actions"]) if cfg.cql.algo in ("iql", "cql_awr") else None
    stage = flat["stage"][idx]
    fingers = np.r_[7:9, 16:18]  # per arm: 7 joints, then 2 fingers
    joints = np.setdiff1d(np.arange(err.shape[1]), fingers)
    rows = {}
    for k in sorted(set(stage.tolist())) + ["all"]:
        m = np.ones(len(idx), bool) if k == "all" else stage == k
        if not m.any():
            continue
        # the runner's own diagnostics on this stage's transitions, and what only this tool adds
        rows[str(k)] = {"transitions": int(m.sum()),
                        **diagnostics(algo, {name: v[torch.as_tensor(m)] for name, v in batch.items()}),
                        "action_rms_joints": float(np.sqrt((err[m][:, joints] ** 2).mean())),
                        "action_rms_fingers": float(np.sqrt((err[m][:, fingers] ** 2).mean())),
                        "mc_return_mean": float(ret[idx][m].mean())}
        if adv is not None:  # IQL, CQL-AWR: how far the advantage weights shrink the batch
            a, p = adv[torch.as_tensor(m)], cfg.cql.algo  # keys prefixed iql_ or cql_awr_
            w, won = advantage_weights(a, cfg.cql), batch["success"][torch.as_tensor(m)].bool()
            rows[str(k)].update({f"{p}_advantage_std": float(a.std()), f"{p}_weight_max": float(w.max()),
                                 f"{p}_weight_ess": float(w.sum() ** 2 / (w**2).sum() / len(w)),
                                 f"{p}_advantage_success_auc": roc_auc(a, won),
                                 f"{p}_weight_share_successful": float(w[won].sum() / w.sum()),
                                 "share_successful": float(won.float().mean())})
    print(json.dumps({"run": args.run, "algo": cfg.cql.algo, "success": cfg.cql.success, "reward": cfg.cql.reward,
                      "updates": algo.steps,
                      "by_stage_reached": rows}, indent=1))


if __name__ == "__main__":
    main()
