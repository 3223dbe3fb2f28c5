"""`mixline report curves`: learning curves of one or more training runs as a PNG."""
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
    p.set_defaults(run=run)


def run(args) -> int:
    from mixline.report.curves import plot_runs

    if not args.out.lower().endswith(".png"):
        raise ConfigError(f"--out must end in .png, got '{args.out}'")
    runs = {}
    for item in args.runs:
        label, _, path = item.rpartition("=")
        runs[label or path] = path
    print(plot_runs(runs, args.out, args.title, args.x))
    return 0
