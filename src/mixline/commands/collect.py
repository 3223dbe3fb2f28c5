"""`mixline collect`: whole-task episodes on coffee/full from the scripted expert, the chained
stage policies or a mix, written as a Minari dataset."""
from __future__ import annotations

import argparse
import json

from mixline.config import ConfigError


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
                   help="stage policy (grasp_lift, insert, stir), each a checkpoint file or run folder; "
                        "several, comma-separated (e.g. checkpoints of one training's history): each env "
                        "acts with one of them, the envs shared out evenly in a seeded order")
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


def _policy_paths(items: list[str]) -> dict[str, list[str]]:
    out = {}
    for item in items:
        stage, sep, paths = item.partition("=")
        if not sep or not stage or not all(paths.split(",")):
            raise ConfigError(f"--policy takes STAGE=CHECKPOINT[,CHECKPOINT...], got {item!r}")
        out[stage] = paths.split(",")
    return out


def run(args) -> int:
    from mixline.train.config import parse_sets
    from mixline.workflows.collect import CollectSpec, collect_dataset
    sets = parse_sets(args.sets)
    if set(sets) - {"env"}:
        raise ConfigError("collect --set takes env.KEY=VALUE only")
    r = collect_dataset(CollectSpec(
        source=args.source, policies=_policy_paths(args.policies), noise_scale=args.noise_scale,
        switch_delay=args.switch_delay, expert_fraction=args.expert_fraction, episodes=args.episodes,
        num_envs=args.num_envs, seed=args.seed, env=sets.get("env", {}), out=args.out, dataset_id=args.dataset_id,
        overwrite=args.overwrite, threads=args.threads, command="mixline " + " ".join(args.argv), quiet=args.quiet))
    table = (f"{r.episodes} episodes ({r.transitions} transitions) from {r.source}, seed {r.seed}: "
             f"success {100 * r.success_rate:.1f}%, stage reached {r.stage_reached_counts}, "
             f"mean length {r.mean_length:.1f}\ndataset {r.dataset} (id {r.dataset_id}), "
             f"{r.total_wall_clock_s:.1f} s")
    print(json.dumps(r.to_dict(), indent=2) if args.json else table)
    return 0
