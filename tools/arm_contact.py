"""How often a stage-2 (insert) policy presses the arms together: episodes from a start bank whose
largest arm-arm contact force exceeds 50 N (the task's collision_force), among all and among the
successful ones.

    python tools/arm_contact.py INSERT_RUN_OR_CHECKPOINT START_BANK SEED [--episodes 128]
"""
from __future__ import annotations

import argparse

import torch

from mixline.envs.registry import make_env
from mixline.evaluation import run_episodes
from mixline.train.actor import LoadedPolicy
from mixline.workflows.evaluate import eval_env_config


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("policy")
    ap.add_argument("bank")
    ap.add_argument("seed", type=int)
    ap.add_argument("--episodes", type=int, default=128)
    args = ap.parse_args()
    torch.set_num_threads(1)
    lp = LoadedPolicy(args.policy)
    env = make_env("coffee/insert", num_envs=64, seed=args.seed, num_threads=1,
                   **eval_env_config(lp, "coffee/insert", {}, args.bank))
    try:
        run = run_episodes(env, lp.actor(env), args.episodes)
    finally:
        env.close()
    force, ok = torch.tensor(run.max_arm_arm_force), torch.tensor(run.success)
    print(f"successes {int(ok.sum())}/{run.episodes}; arm-arm > 50 N: {int((force > 50).sum())} episodes, "
          f"{int(((force > 50) & ok).sum())} of them successful; largest {float(force.max()):.1f} N")


if __name__ == "__main__":
    main()
