"""`mixline eval`: success rate (95% CI), return, per-term rewards and episode length of a trained
policy; optional video, state bank of its success states, and TorchScript/ONNX export."""
from __future__ import annotations

import argparse
import json

from mixline.commands.common import result_table
from mixline.config import ConfigError


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "eval", help="evaluate a trained policy",
        description="Runs the deterministic policy (the Gaussian mean) of a training checkpoint on a task, "
                    "episodes ending at success, with the env config it was trained with (plus --set env.*), "
                    "and reports success with a 95%% Wilson interval, mean return, per-term reward means "
                    "and episode length. The in-episode wait rule applies as trained (--wait-rule).",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("checkpoint", help="a checkpoint file or a run folder (uses checkpoints/latest.pt)")
    p.add_argument("--task", default=None, help="task to evaluate on (default: the one trained on)")
    p.add_argument("--episodes", type=int, default=256)
    p.add_argument("--num-envs", type=int, default=64)
    p.add_argument("--seed", type=int, default=1000, help="env seed (use one not seen in training)")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="env.KEY=VALUE",
                   help="override an env config key for evaluation")
    p.add_argument("--state-bank", default=None,
                   help="insert/stir: reset from this bank (default: start_states_eval.npz beside the checkpoint, "
                        "else the run's held-out bank, else its training bank)")
    p.add_argument("--wait-rule", choices=("auto", "on", "off"), default="auto",
                   help="in-episode wait rule: as trained (auto), forced on or off")
    p.add_argument("--save-bank", default=None, help="save the success end states here (.npz) for the next stage")
    p.add_argument("--export", default=None, help="write policy.pt (TorchScript) and policy.onnx to this folder")
    p.add_argument("--video", default=None, help="record env 0's first episode to this .mp4/.gif")
    p.add_argument("--threads", type=int, default=0, help="physics threads (0 = all cores)")
    p.add_argument("--device", default="cpu", help="cpu, cuda[:K] (MuJoCo Warp) or warp-cpu")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object on stdout")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(run=run)


def run(args) -> int:
    from mixline.train.config import parse_sets
    from mixline.workflows.evaluate import EvalSpec, evaluate
    sets = parse_sets(args.sets)
    if set(sets) - {"env"}:
        raise ConfigError("eval --set takes env.KEY=VALUE only")
    result = evaluate(EvalSpec(
        checkpoint=args.checkpoint, task=args.task, episodes=args.episodes, num_envs=args.num_envs, seed=args.seed,
        env=sets.get("env", {}), state_bank=args.state_bank, wait_rule=args.wait_rule, save_bank=args.save_bank,
        export=args.export, video=args.video, threads=args.threads, device=args.device, quiet=args.quiet)).to_dict()
    print(json.dumps(result, indent=2) if args.json else result_table(result))
    return 0
