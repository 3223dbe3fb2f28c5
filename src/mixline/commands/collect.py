"""`mixline collect`: whole-task episodes on coffee/full from the scripted expert, the chained
stage policies or a mix, written as a Minari dataset."""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from mixline.commands.common import check_episode_args
from mixline.config import ConfigError

STAGES = ("grasp_lift", "insert", "stir")
# Stage-task keys of a policy's training env config that do not carry over to the full task.
STAGE_ONLY_KEYS = ("stage", "episode_length", "state_bank", "state_bank_fraction", "truncate_on_success",
                   "terminate_on_success", "num_threads")


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "collect", help="record whole-task episodes as a Minari dataset",
        description="Runs coffee/full on many envs in parallel and records every transition (observations "
                    "N+1-aligned, actions, full-task reward, terminated/truncated, stage reached, acting "
                    "source, success) into a Minari dataset (HDF5). Sources: the scripted expert; the stage "
                    "policies chained (stage k+1's policy takes over at stage k's success); or mixed (a "
                    "share of the envs driven by the expert, the rest by the policies). With policies, the "
                    "env config is the grasp_lift policy's training config (plus --set env.*). Episodes end "
                    "at whole-task success as a truncation (env.truncate_on_success).",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--source", choices=("expert", "policies", "mixed"), default="expert")
    p.add_argument("--policy", dest="policies", action="append", default=[], metavar="STAGE=CHECKPOINT",
                   help="stage policy (grasp_lift, insert, stir), each a checkpoint file or run folder")
    p.add_argument("--noise-scale", type=float, default=0.0,
                   help="policies/mixed: act with each stage policy's trained Gaussian noise times this factor "
                        "(0 = deterministic means; 1 = the policies' own sampling). Widens the states the dataset "
                        "covers around the policies' trajectories; the executed (noisy) actions are recorded")
    p.add_argument("--switch-delay", type=int, default=0,
                   help="policies/mixed: stage k's policy keeps acting this many steps after stage k's success "
                        "before stage k+1's takes over (0 = the step after)")
    p.add_argument("--expert-fraction", type=float, default=0.5, help="mixed: share of envs driven by the expert")
    p.add_argument("--episodes", type=int, default=256)
    p.add_argument("--num-envs", type=int, default=64)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="env.KEY=VALUE")
    p.add_argument("--out", default=None,
                   help="dataset folder (default: runs/datasets/DATASET_ID; MINARI_DATASETS_PATH=runs/datasets "
                        "then lets minari.load_dataset find it)")
    p.add_argument("--dataset-id", default=None, help="Minari dataset id (default: mixline/coffee-full/SOURCE-v0)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing dataset folder")
    p.add_argument("--threads", type=int, default=0, help="physics threads (0 = all cores)")
    p.add_argument("--json", action="store_true")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(run=run)


def _policy_paths(items: list[str], needed: bool) -> dict[str, str]:
    out = {}
    for item in items:
        stage, sep, path = item.partition("=")
        if not sep or stage not in STAGES:
            raise ConfigError(f"--policy takes STAGE=CHECKPOINT with STAGE one of {STAGES}, got {item!r}")
        out[stage] = path
    if needed and set(out) != set(STAGES):
        raise ConfigError(f"--source policies/mixed needs --policy for every stage {STAGES}; missing "
                          f"{sorted(set(STAGES) - set(out))}")
    if not needed and out:
        raise ConfigError("--policy is for --source policies or mixed")
    return out


def run(args) -> int:
    check_episode_args(args)
    if args.switch_delay < 0:
        raise ConfigError(f"--switch-delay must be >= 0, got {args.switch_delay}")
    if args.noise_scale < 0:
        raise ConfigError(f"--noise-scale must be >= 0, got {args.noise_scale}")
    if args.noise_scale > 0 and args.source == "expert":
        raise ConfigError("--noise-scale is for --source policies or mixed")
    if not 0.0 <= args.expert_fraction <= 1.0:
        raise ConfigError(f"--expert-fraction must be in [0, 1], got {args.expert_fraction}")
    paths = _policy_paths(args.policies, args.source != "expert")
    import torch

    from mixline.control.expert import CoffeeExpert
    from mixline.data.collect import ExpertSource, Mixed, StageChain, collect
    from mixline.data.dataset import write_dataset
    from mixline.envs.registry import make_env
    from mixline.train.actor import LoadedPolicy
    from mixline.train.config import parse_sets

    t_start = time.perf_counter()
    torch.set_num_threads(1)
    sets = parse_sets(args.sets)
    if set(sets) - {"env"}:
        raise ConfigError("collect --set takes env.KEY=VALUE only")
    loaded = {stage: LoadedPolicy(path) for stage, path in paths.items()}
    # Success ends an episode as a truncation: the dataset's episodes stop where the task is done,
    # and the success step is a time-out (bootstrapped), not a terminal with no future reward.
    env_kw = {"truncate_on_success": True}
    if loaded:
        env_kw.update({k: v for k, v in loaded["grasp_lift"].env.items() if k not in STAGE_ONLY_KEYS})
    env_kw.update(sets.get("env", {}))
    env = make_env("coffee/full", num_envs=args.num_envs, seed=args.seed, num_threads=args.threads, **env_kw)
    try:
        gen = torch.Generator(device=env.device).manual_seed(args.seed + 104729)
        actors = [loaded[stage].actor(env, noise_scale=args.noise_scale, generator=gen) for stage in STAGES] \
            if loaded else []
        if args.source == "expert":
            actor = ExpertSource(CoffeeExpert(env))
        elif args.source == "policies":
            actor = StageChain(env, actors, args.switch_delay)
        else:
            actor = Mixed(env, CoffeeExpert(env), StageChain(env, actors, args.switch_delay),
                          round(args.expert_fraction * args.num_envs))
        bar = None
        if not args.quiet:
            from tqdm import tqdm
            bar = tqdm(total=args.episodes, unit="ep", dynamic_ncols=True, file=sys.stderr,
                       desc=f"collect {args.source}")
        episodes, summary = collect(env, actor, args.episodes, args.seed,
                                    progress=(lambda k: bar.update(k - bar.n)) if bar else None)
        if bar is not None:
            bar.close()
        sources = ["expert"] if args.source == "expert" else (
            [f"policy:{s}" for s in STAGES] + (["expert"] if args.source == "mixed" else []))
        dataset_id = args.dataset_id or f"mixline/coffee-full/{args.source}-v0"
        out = Path(args.out) if args.out else Path("runs/datasets") / dataset_id
        env_config = {**env_kw, "episode_length": env.episode_length}
        meta = {"command": "mixline " + " ".join(sys.argv[1:]), "source": args.source, "seed": args.seed,
                "num_envs": args.num_envs, "policies": paths, "noise_scale": args.noise_scale,
                "switch_delay": args.switch_delay, "expert_fraction":
                args.expert_fraction if args.source == "mixed" else None, "summary": summary,
                "source_ids": {"expert": 0, "grasp_lift": 1, "insert": 2, "stir": 3}}
        write_dataset(out, dataset_id, episodes, "coffee/full", env_config, env.obs_dim, env.action_dim, sources,
                      meta, overwrite=args.overwrite)
    finally:
        env.close()
    result = {"dataset": str(out), "dataset_id": dataset_id, **summary, "source": args.source, "seed": args.seed,
              "noise_scale": args.noise_scale,
              "total_wall_clock_s": round(time.perf_counter() - t_start, 2)}
    table = (f"{result['episodes']} episodes ({result['transitions']} transitions) from {args.source}, "
             f"seed {args.seed}: "
             f"success {100 * result['success_rate']:.1f}%, stage reached {result['stage_reached_counts']}, "
             f"mean length {result['mean_length']:.1f}\ndataset {out} (id {dataset_id}), "
             f"{result['total_wall_clock_s']:.1f} s")
    print(json.dumps(result, indent=2) if args.json else table)
    return 0
