"""`mixline eval`: success rate (95% CI), return, per-term rewards and episode length of a trained
policy; optional video, state bank of its success states, and TorchScript/ONNX export."""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from mixline.commands.common import check_episode_args, result_table, video_recorder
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
    p.add_argument("--state-bank", default=None, help="insert/stir: reset from this bank (default: the training one)")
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
    check_episode_args(args)
    import torch

    from mixline.envs.registry import make_env
    from mixline.evaluation import run_episodes, save_success_bank, summarize
    from mixline.train.actor import LoadedPolicy
    from mixline.train.config import parse_sets
    from mixline.train.export import export_onnx, export_torchscript

    t_start = time.perf_counter()
    torch.set_num_threads(1)
    loaded = LoadedPolicy(args.checkpoint)
    policy = loaded.policy
    task = args.task or loaded.task
    sets = parse_sets(args.sets)
    if set(sets) - {"env"}:
        raise ConfigError("eval --set takes env.KEY=VALUE only")
    same_family = task.split("/")[0] == loaded.task.split("/")[0]  # coffee env keys mean nothing to ant
    env_kw = {**(loaded.env if same_family else {}), **sets.get("env", {}), "num_threads": args.threads}
    if task.startswith("coffee/"):  # stage tasks: an episode ends at its success
        env_kw.update(terminate_on_success=True, truncate_on_success=False)
    env_kw.pop("state_bank_fraction", None)  # a training aid: evaluation uses the task's own starts
    if args.state_bank:
        env_kw["state_bank"] = args.state_bank
    if task.split("/")[-1] not in ("insert", "stir"):
        env_kw.pop("state_bank", None)
    elif not env_kw.get("state_bank"):
        raise ConfigError(f"{task} starts from a state bank: pass --state-bank FILE")
    env = make_env(task, num_envs=args.num_envs, seed=args.seed, device=args.device, **env_kw)
    try:
        actor = loaded.actor(env, args.wait_rule)
    except ConfigError:
        env.close()
        raise
    wait = actor.wait
    try:
        writer, on_step = video_recorder(args.video, env) if args.video else (None, None)
        try:
            if not args.quiet:
                print(f"evaluating {loaded.path} on {task}: {args.episodes} episodes, {args.num_envs} envs, "
                      f"seed {args.seed}", file=sys.stderr)
            ep_run = run_episodes(env, actor, args.episodes,
                                  record_success_states=bool(args.save_bank), on_step=on_step)
        finally:
            if writer is not None:
                writer.close()
        summary = summarize(ep_run, task.split("/")[-1])
        if args.save_bank and ep_run.success_states:
            save_success_bank(env, ep_run, args.save_bank, {"source": f"mixline eval {task}",
                                                            "checkpoint": loaded.path, "seed": args.seed,
                                                            "episodes": ep_run.episodes})
            summary["saved_bank"] = {"path": str(args.save_bank), "rows": len(ep_run.success_states)}
        elif args.save_bank:  # the result still counts; there is just nothing to save
            print(f"mixline eval: no successful episodes: no state bank written to {args.save_bank}", file=sys.stderr)
            summary["saved_bank"] = {"path": None, "rows": 0}
    finally:
        env.close()
    result = {**summary, "checkpoint": loaded.path, "policy_kind": "offline" if loaded.offline else "ppo",
              "trained_iterations": loaded.iteration, "trained_env_steps": loaded.env_steps, "seed": args.seed,
              "num_envs": args.num_envs, "episode_length": env.episode_length,
              "env_config": {k: v for k, v in env_kw.items() if k != "num_threads"},
              "wait_rule": wait.hold if wait else False, "wait_phase": wait.phase_name if wait else None,
              "total_wall_clock_s": round(time.perf_counter() - t_start, 2)}
    if args.export:
        out = Path(args.export)
        result["export"] = {"torchscript": str(export_torchscript(policy, out / "policy.pt"))}
        onnx = export_onnx(policy, out / "policy.onnx")
        result["export"]["onnx"] = str(onnx) if onnx else None
    if args.video:
        result["video"] = str(args.video)
    print(json.dumps(result, indent=2) if args.json else result_table(result))
    return 0
