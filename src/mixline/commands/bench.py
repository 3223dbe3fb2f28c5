"""`mixline bench env`: env steps/s against the raw MuJoCo bound on the same worlds, and thread scaling."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from mixline.config import ConfigError


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("bench", help="benchmarks", description="Benchmarks.")
    targets = p.add_subparsers(dest="bench_target", required=True, metavar="TARGET")
    e = targets.add_parser(
        "env", help="env throughput vs raw mj_step on the same worlds, 1..T threads",
        description="Measures env steps/s through the full env API and plain mujoco.mj_step on copies of "
                    "the same worlds (same model, substeps, thread split), at 1..T threads, interleaved and "
                    "repeated; reports medians, env/raw ratios and thread speedups.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    e.add_argument("--task", default="coffee/grasp_lift", help="registered task name")
    e.add_argument("--num-envs", type=int, default=64, help="parallel worlds")
    e.add_argument("--threads", type=int, default=2,
                   help="largest physics thread count (1, powers of two below it and it are measured)")
    e.add_argument("--seconds", type=float, default=5.0, help="timed seconds per measurement")
    e.add_argument("--repeats", type=int, default=3, help="interleaved repeats (medians are reported)")
    e.add_argument("--slice", type=float, default=0.25,
                   help="seconds per round-robin slice; the configurations are interleaved at this grain")
    e.add_argument("--warmup", type=int, default=5, help="untimed batch steps before each measurement")
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--json", action="store_true", help="print the result as one JSON object on stdout")
    e.add_argument("--out", default=None, help="also write the JSON result to this file")
    e.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    p.set_defaults(run=run)


def run(args) -> int:
    if args.bench_target != "env":  # argparse restricts the choices; kept for direct callers
        raise ConfigError(f"unknown bench target '{args.bench_target}'")
    from mixline.bench.env_throughput import BenchConfig, format_table, run_benchmark

    cfg = BenchConfig(task=args.task, num_envs=args.num_envs, threads=args.threads, seconds=args.seconds,
                      repeats=args.repeats, warmup_steps=args.warmup, slice_seconds=args.slice,
                      seed=args.seed)
    cfg.validate()
    out = Path(args.out) if args.out else None
    if out is not None and out.is_dir():
        raise ConfigError(f"--out {out} is a directory; give a file name")

    def log(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    result = run_benchmark(cfg, log=None if args.quiet else log)
    text = json.dumps(result, indent=2)
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text + "\n")
    if args.json:
        print(text)
        if not args.quiet:
            log(format_table(result))
    else:
        print(format_table(result))
    return 0
