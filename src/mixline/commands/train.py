"""`mixline train`: PPO with wait training on a task, from a preset plus `--set` overrides."""
from __future__ import annotations

import argparse
import json

from mixline.workflows.training import TRAJECTORY_BANK_EPISODES, TRAJECTORY_BANK_NEAR_EVERY


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "train", help="train a policy with PPO (+ wait training)",
        description="Trains PPO on a task. The preset (mixline/configs/train/<preset>.yaml) sets env count, horizon, "
                    "minibatches, wait phases and budgets; --set section.key=value overrides any key "
                    "(sections run, ppo, wait, env; 'wait=off' switches wait training off). Writes "
                    "RUN_DIR/{config.json,history.jsonl,tb/,checkpoints/latest.pt,policy.pt}; --resume continues "
                    "RUN_DIR's checkpoint exactly where it stopped.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--task", default="coffee/grasp_lift", help="registered task name")
    p.add_argument("--preset", default="cpu", help="smoke | cpu | gpu, or a path to a YAML preset")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config key, e.g. ppo.lr=3e-4, run.num_envs=128, env.gripper=auto, wait=off")
    p.add_argument("--run-dir", default=None, help="output folder (default runs/train/<stage>-<preset>-s<seed>)")
    p.add_argument("--resume", action="store_true", help="continue the checkpoint in --run-dir")
    p.add_argument("--algo", choices=("ppo", "ppo_cql"), default="ppo",
                   help="ppo_cql: CQL+PPO (ppo.cql=true; D = ppo.cql_dataset or the agent's own earlier rollouts)")
    p.add_argument("--bank-from", choices=("expert",), default=None,
                   help="insert/stir: build the start state bank with the scripted expert "
                        "(otherwise pass --set env.state_bank=FILE, e.g. from `mixline eval --save-bank`); "
                        "grasp_lift: start env.state_bank_fraction of the episodes from states along expert episodes "
                        "(built without this flag too when the fraction is below 1)")
    p.add_argument("--bank-episodes", type=int, default=None,
                   help=f"expert episodes for the bank (default: 512; grasp_lift: {TRAJECTORY_BANK_EPISODES})")
    p.add_argument("--bank-near-every", type=int, default=TRAJECTORY_BANK_NEAR_EVERY,
                   help="grasp_lift: keep every N-th state of the expert's final approach (an arm within 6 cm "
                        "of its grasp site, not yet holding) in the bank, the other states every 4th; 0: every 4th too")
    p.add_argument("--init-from", default=None, metavar="CKPT",
                   help="start from this checkpoint's policy and value weights (and normalizers), everything else "
                        "new: seed, optimizer, envs, budget (how the recipe retries a stalled stage)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(run=run)


def run(args) -> int:
    from mixline.workflows.training import TrainSpec, train
    result = train(TrainSpec(
        task=args.task, preset=args.preset, sets=tuple(args.sets), run_dir=args.run_dir, resume=args.resume,
        algo=args.algo, bank_from=args.bank_from, bank_episodes=args.bank_episodes,
        bank_near_every=args.bank_near_every, init_from=args.init_from, quiet=args.quiet))
    if isinstance(result, str):  # ranks other than 0: only the stop reason
        return 130 if result == "interrupted" else 0
    print(json.dumps(result.to_dict()))
    return 130 if result.stop == "interrupted" else 0
