"""`mixline run`: the whole Mixline recipe end to end, resumable, with a report."""
from __future__ import annotations

import argparse
import json
import sys


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "run", help="the whole Mixline pipeline: stages -> dataset -> CQL -> evaluation -> report",
        description="Trains stage 1 (PPO with wait training), saves its success states, trains stage 2 from "
                    "them, then stage 3; collects the whole-task dataset with the chained stage policies; "
                    "learns CQL and BC offline (and, with --with-baseline, PPO on coffee/full from scratch with "
                    "the same env-step budget); evaluates them on coffee/full; writes report.md with plots and "
                    "a video, and report.json. "
                    "Each step's result is cached in the output folder: run the same command again to "
                    "resume an interrupted run.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--preset", default="cpu", help="mixline/configs/run/<preset>.yaml (smoke, cpu, gpu) or a YAML path")
    p.add_argument("--out", default=None, help="output folder (default: runs/mixline-<preset>)")
    p.add_argument("--stage-policies", default=None, metavar="DIR",
                   help="take the stage policies found in DIR/<stage>/ (e.g. the shipped checkpoints) instead of "
                        "training them; stages not found there are trained")
    p.add_argument("--seed", type=int, default=None,
                   help="one seed for every step (each step's seed is derived from it; report.json lists them)")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                   help="override a run-preset key (collect_episodes=128), every stage's training key "
                        "(train.ppo.lr=1e-4) or the offline learners' (offline.run.updates=2000)")
    p.add_argument("--with-baseline", action="store_true",
                   help="also train PPO on coffee/full from scratch with the stages' env-step budget (variant d)")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(run=run)


def run(args) -> int:
    import dataclasses

    from mixline.workflows.recipe import Pipeline, RunRecipe, with_overrides
    recipe = with_overrides(RunRecipe.load(args.preset), args.sets)
    if args.stage_policies:
        recipe = dataclasses.replace(recipe, stage_policies=args.stage_policies)
    if args.seed is not None:
        recipe = dataclasses.replace(recipe, seed=args.seed)
    if args.with_baseline:
        recipe = dataclasses.replace(recipe, baseline=True)
    out = args.out or f"runs/mixline-{args.preset.split('/')[-1].removesuffix('.yaml')}"

    def log(msg):
        if not args.quiet:
            print(msg, file=sys.stderr, flush=True)

    overrides = [*args.sets, *([f"seed={args.seed}"] if args.seed is not None else []),
                 *(["baseline=true"] if args.with_baseline else []),
                 *([f"stage_policies={args.stage_policies}"] if args.stage_policies else [])]
    result = Pipeline(recipe, out, log, preset=args.preset, overrides=overrides).run()
    print(json.dumps(result))
    return 0
