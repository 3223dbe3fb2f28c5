"""`mixline report curves`: learning curves of one or more training runs as a PNG.
`mixline report stages`: one stage's figures over several recipe runs, as JSON."""
from __future__ import annotations

import argparse

from mixline.config import ConfigError


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("report", help="plots of runs", description="Plots of training runs.")
    targets = p.add_subparsers(dest="report_target", required=True, metavar="TARGET")
    c = targets.add_parser(
        "curves", help="learning curves (success, per-arm sub-goals, return vs wall-clock or env steps)",
        description="Reads RUN_DIR/history.jsonl of each run and plots training success (rolling), per-arm "
                    "sub-goal rates and return against wall-clock minutes or env steps, marking wait-phase "
                    "changes.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    c.add_argument("runs", nargs="+", metavar="[LABEL=]RUN_DIR")
    c.add_argument("--out", required=True, help="PNG file")
    c.add_argument("--title", default="")
    c.add_argument("--x", choices=("minutes", "steps"), default="minutes",
                   help="x axis: wall-clock minutes, or env steps (for runs that ran under different loads)")
    st = targets.add_parser(
        "stages", help="one stage over several recipe runs (seeds): final success, training figures, as JSON",
        description="Reads each `mixline run` folder's step results for STAGE (its training and its final "
                    "evaluation on a seed no step used) and writes them, one row per run, to --json.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    st.add_argument("stage", choices=("grasp_lift", "insert", "stir"))
    st.add_argument("runs", nargs="+", metavar="RUN_DIR", help="folders of finished mixline runs")
    st.add_argument("--json", required=True, metavar="PATH")
    p.set_defaults(run=run)


def run(args) -> int:
    if args.report_target == "stages":
        import json

        from mixline.report.stage_seeds import write_stage_seeds
        out = write_stage_seeds(args.stage, args.runs, args.json, "mixline " + " ".join(args.argv))
        print(json.dumps({k: out[k] for k in ("stage", "seeds", "at_least_0.9")}
                         | {"success": [r["success"] for r in out["runs"]]}))
        return 0
    from mixline.report.curves import plot_runs

    if not args.out.lower().endswith(".png"):
        raise ConfigError(f"--out must end in .png, got '{args.out}'")
    runs = {}
    for item in args.runs:
        label, _, path = item.rpartition("=")
        runs[label or path] = path
    print(plot_runs(runs, args.out, args.title, args.x))
    return 0
