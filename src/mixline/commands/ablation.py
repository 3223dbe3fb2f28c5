"""`mixline ablation`: PPO vs CQL+PPO (and named variants of either) over tasks and seeds, curves
and a table."""
from __future__ import annotations

import argparse
import json


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "ablation", help="PPO vs CQL+PPO over tasks and seeds: learning curves and a table",
        description="Trains every (task, algo, seed) with `mixline train --preset PRESET --algo ALGO` one after "
                    "another (a finished run is kept and skipped, an interrupted one resumed, with any new budget: "
                    "run.max_iterations/max_minutes/stop_success), then draws one "
                    "panel per task (mean and 95%% t-band over seeds) and a table of final returns / success "
                    "(mean over the last 10%% of iterations, 95%% t-interval over seeds; with --eval-episodes also "
                    "the final policies' evaluated success or return).",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--tasks", default="ant,humanoid,coffee/grasp_lift", help="comma-separated (ant, humanoid aliases)")
    p.add_argument("--algos", default="ppo,ppo_cql",
                   help="comma-separated arms, each ALGO (ppo, ppo_cql) or NAME=ALGO: a named variant with its own "
                        "--arm-set overrides and run folders (e.g. placebo=ppo_cql)")
    p.add_argument("--seeds", type=int, default=3, help="training seeds per cell: --first-seed, +1, ...")
    p.add_argument("--first-seed", type=int, default=0)
    p.add_argument("--preset", default="cpu")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                   help="extra training overrides for every run")
    p.add_argument("--task-set", dest="task_sets", action="append", default=[], metavar="TASK:KEY=VALUE",
                   help="a training override for the runs of one task (e.g. its budget)")
    p.add_argument("--arm-set", dest="arm_sets", action="append", default=[], metavar="ARM:KEY=VALUE",
                   help="a training override for the runs of one arm (e.g. placebo:ppo.cql_target=1e9)")
    p.add_argument("--dataset", dest="datasets", action="append", default=[], metavar="TASK=PATH",
                   help="D of TASK's ppo_cql-arm runs: a `mixline collect` folder (ppo.cql_dataset); "
                        "default: the agent's own earlier rollouts")
    p.add_argument("--eval-episodes", type=int, default=0,
                   help="evaluate each finished run's final policy (`mixline eval`, deterministic, the task's own "
                        "starts) over this many episodes into its eval.json; the table adds eval success (coffee) "
                        "or eval return rows; 0: no evaluation")
    p.add_argument("--eval-seed", type=int, default=1000, help="env seed of those evaluations")
    p.add_argument("--report-only", action="store_true",
                   help="train nothing: curves and table of the finished runs (cells without one are left out; "
                        "--eval-episodes still evaluates finished runs that have no eval.json)")
    p.add_argument("--out", default="runs/ablation")
    p.add_argument("--json", default=None, metavar="PATH",
                   help="also write every run's figures (seed, evaluated success with its 95%% interval under "
                        "'success', iterations, env steps, wall-clock, rolling training success) with the code "
                        "version and machine to PATH")
    p.add_argument("--merge", action="append", default=[], metavar="JSON[:ARM,ARM]",
                   help="train nothing: merge the --json files of earlier ablations (optionally only the named arms' "
                        "runs) into --json, the summary and tests recomputed over all runs, and draw their held-out "
                        "curves next to it (.png)")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(run=run)


def run(args) -> int:
    from mixline.config import ConfigError
    from mixline.workflows.ablation import AblationSpec, merge_ablations, run_ablation
    if args.merge:
        if not args.json:
            raise ConfigError("ablation --merge needs --json PATH (where the merged JSON goes)")
        out = merge_ablations(args.merge, args.json, command="mixline " + " ".join(args.argv))
        print(json.dumps({"json": args.json, "plot": out["plot"], "runs": len(out["runs"])}))
        return 0
    res = run_ablation(AblationSpec(
        tasks=tuple(args.tasks.split(",")), arms=args.algos, seeds=args.seeds, first_seed=args.first_seed,
        preset=args.preset, sets=tuple(args.sets), task_sets=tuple(args.task_sets), arm_sets=tuple(args.arm_sets),
        datasets=tuple(args.datasets), eval_episodes=args.eval_episodes, eval_seed=args.eval_seed,
        report_only=args.report_only, out=args.out, json_path=args.json, command="mixline " + " ".join(args.argv),
        quiet=args.quiet))
    if res.stop == "interrupted":
        return 130
    print(res.markdown if not args.quiet else json.dumps({"plot": res.plot, "table": res.table}))
    return 0
