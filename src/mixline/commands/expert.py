"""`mixline expert`: run the scripted expert on a coffee task and report its success rate."""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

from mixline.commands.common import check_episode_args, result_table
from mixline.config import ConfigError

STAGE_TASKS = ("coffee/grasp_lift", "coffee/insert", "coffee/stir", "coffee/full")


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "expert", help="run the scripted expert and report success",
        description="Rolls out the batched scripted expert (mixline.control.expert) on a coffee task, "
                    "episodes ending at success, and reports the success rate with a 95%% Wilson interval, "
                    "mean episode length, per-stage success, failures by kind and wall-clock time. "
                    "coffee/insert and coffee/stir start from a state bank: --state-bank, or (default) one "
                    "built first by running the expert on the previous stages.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--task", default="coffee/full", choices=STAGE_TASKS)
    p.add_argument("--episodes", type=int, default=256, help="episodes to count (spread evenly over the envs)")
    p.add_argument("--num-envs", type=int, default=64)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--state-bank", default=None,
                   help="reset insert/stir episodes from this bank instead of building one")
    p.add_argument("--bank-episodes", type=int, default=None,
                   help="episodes per previous stage when building the start bank (default: --episodes)")
    p.add_argument("--save-bank", default=None, help="save the end states of the successful episodes here (.npz)")
    p.add_argument("--episode-length", type=int, default=None, help="override the task's episode length")
    p.add_argument("--video", default=None, help="record env 0's first episode to this .mp4/.gif")
    p.add_argument("--threads", type=int, default=0, help="physics threads (0 = all cores)")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object on stdout")
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    p.set_defaults(run=run)


def run(args) -> int:
    check_episode_args(args)
    stage = args.task.split("/", 1)[1]
    if args.state_bank and stage not in ("insert", "stir"):
        raise ConfigError(f"--state-bank only applies to coffee/insert and coffee/stir, not {args.task}")
    if args.save_bank and stage == "full":
        raise ConfigError("--save-bank saves stage end states; use it with a stage task, not coffee/full")

    import torch

    from mixline.control.banks import PREVIOUS_STAGE, build_bank
    from mixline.control.expert import CoffeeExpert
    from mixline.envs.registry import make_env
    from mixline.evaluation import run_episodes, save_success_bank, summarize
    from mixline.report.video import video_recorder

    torch.set_num_threads(1)  # the expert's tensors are small; leave the cores to the physics threads

    def log(msg: str) -> None:
        if not args.quiet:
            print(msg, file=sys.stderr, flush=True)

    import time
    t_start = time.perf_counter()
    env_kw = {"num_threads": args.threads}
    if args.episode_length is not None:
        env_kw["episode_length"] = args.episode_length
    result: dict = {}
    with tempfile.TemporaryDirectory(prefix="mixline_expert_") as tmp:
        bank = args.state_bank or ""
        if bank:
            _check_bank_source(bank, stage, PREVIOUS_STAGE[stage])
        if stage in PREVIOUS_STAGE and not bank:
            bank = str(Path(tmp) / f"{PREVIOUS_STAGE[stage]}_end.npz")
            n_bank = args.bank_episodes or args.episodes
            log(f"building the start bank: expert on the stages before {stage} ({n_bank} episodes each)")
            prev_kw = {"num_threads": args.threads}
            result["start_bank"] = {"episodes_per_stage": n_bank, "seed": args.seed + 1,
                                    "stages": build_bank(PREVIOUS_STAGE[stage], bank, n_bank, args.num_envs,
                                                         args.seed + 1, log, **prev_kw)}
        env = make_env(args.task, num_envs=args.num_envs, seed=args.seed, terminate_on_success=True,
                       state_bank=bank, **env_kw)
        try:
            expert = CoffeeExpert(env)
            writer, on_step = video_recorder(args.video, env) if args.video else (None, None)
            try:
                log(f"running the expert on {args.task}: {args.episodes} episodes on {args.num_envs} envs, "
                    f"seed {args.seed}")
                ep_run = run_episodes(env, expert, args.episodes, record_success_states=bool(args.save_bank),
                                      on_step=on_step)
            finally:
                if writer is not None:
                    writer.close()
            summary = summarize(ep_run, stage)
            if args.save_bank:
                save_success_bank(env, ep_run, args.save_bank,
                                  {"source": f"mixline expert {args.task}", "seed": args.seed,
                                   "episodes": ep_run.episodes})
                summary["saved_bank"] = {"path": str(args.save_bank), "rows": len(ep_run.success_states)}
        finally:
            env.close()
    result = {**summary, "seed": args.seed, "num_envs": args.num_envs, "episode_length": env.episode_length,
              "total_wall_clock_s": round(time.perf_counter() - t_start, 2),
              **({"state_bank": args.state_bank} if args.state_bank else {}), **result}
    if args.video:
        result["video"] = str(args.video)
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print(result_table(result))
    return 0


def _check_bank_source(path: str, stage: str, previous: str) -> None:
    """Refuse a bank this command saved from another stage (e.g. grasp_lift end states for stir)."""
    from mixline.data.state_bank import StateBank

    source = str(StateBank.load(path).info.get("source", ""))
    prefix = "mixline expert coffee/"
    if source.startswith(prefix) and source[len(prefix):] != previous:
        raise ConfigError(f"state bank '{path}' holds end states of {source[len('mixline expert '):]}; "
                          f"coffee/{stage} starts from coffee/{previous} end states")
