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
                    "learns CQL and BC offline; trains PPO on coffee/full from scratch with the same env-step "
                    "budget; evaluates all four on coffee/full; writes report.md with plots and a video. "
                    "Each step's result is cached in the output folder: run the same command again to "
                    "resume an interrupted run.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--preset", default="cpu", help="configs/run/<preset>.yaml (smoke, cpu, gpu) or a YAML path")
    p.add_argument("--out", default=None, help="output folder (default: runs/mixline-<preset>)")
    p.add_argument("--stage-policies", default=None, metavar="DIR",
                   help="take the stage policies found in DIR/<stage>/ (e.g. the shipped checkpoints) instead of "
                        "training them")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(run=run)


def run(args) -> int:
    from mixline.pipeline import Pipeline, RunRecipe
    import dataclasses
    recipe = RunRecipe.load(args.preset)
    if args.stage_policies:
        recipe = dataclasses.replace(recipe, stage_policies=args.stage_policies)
    out = args.out or f"runs/mixline-{args.preset.split('/')[-1].removesuffix('.yaml')}"

    def log(msg):
        if not args.quiet:
            print(msg, file=sys.stderr, flush=True)

    result = Pipeline(recipe, out, log).run()
    print(json.dumps(result))
    return 0
