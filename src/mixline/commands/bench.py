"""`mixline bench env|ppo|soak|cql|limits`: env throughput against raw MuJoCo, the PPO learner, the soak
test, offline (CQL/BC) update speed, and how far the Pandas go past their joint ranges."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from mixline.bench.soak import TASKS as SOAK_TASKS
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
    e.add_argument("--set", dest="sets", action="append", default=[], metavar="env.KEY=VALUE",
                   help="env config of the measured env (e.g. env.compiled=true); the raw stepper is unchanged")
    e.add_argument("--json", action="store_true", help="print the result as one JSON object on stdout")
    e.add_argument("--out", default=None, help="also write the JSON result to this file")
    e.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    q = targets.add_parser(
        "ppo", help="PPO update samples/s on a synthetic batch; sim vs learn time in real training",
        description="Times one PPO update (the preset's epochs x minibatches) on a random batch shaped like "
                    "the preset's rollout, at each thread count (median of repeats), then runs a few real "
                    "training iterations and reports the fractions of wall-clock in simulation and learning.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    q.add_argument("--task", default="coffee/grasp_lift")
    q.add_argument("--preset", default="cpu")
    q.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE")
    q.add_argument("--threads", type=int, nargs="+", default=[1, 2], help="torch thread counts for the update")
    q.add_argument("--repeats", type=int, default=5)
    q.add_argument("--train-iterations", type=int, default=10,
                   help="real training iterations per round (2 rounds, each followed by the raw replay of its physics; "
                        "0 = skip)")
    q.add_argument("--json", action="store_true")
    q.add_argument("--out", default=None)
    q.add_argument("--quiet", action="store_true")
    s = targets.add_parser(
        "soak", help="reset/step cycles with random and adversarial actions on every coffee task",
        description="Runs CYCLES reset+STEPS cycles per task with action patterns cycling through random, "
                    "saturated high/low, alternating extremes and random signs (and one world's velocities set to NaN "
                    "mid-cycle, which the env must detect and reset); checks every step that no "
                    "NaN/inf reaches observations or rewards; reports steps, resets, physics faults detected "
                    "and memory growth after the warm-up cycles (bar: no NaN out, growth < 5%%). insert and "
                    "stir start from scripted-expert state banks built first.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    s.add_argument("--tasks", default=",".join(SOAK_TASKS),
                   help="comma-separated task names")
    s.add_argument("--num-envs", type=int, default=16)
    s.add_argument("--cycles", type=int, default=20)
    s.add_argument("--steps", type=int, default=200, help="batch steps per cycle")
    s.add_argument("--warmup-cycles", type=int, default=5, help="cycles before the memory baseline is taken")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--no-inject", action="store_true", help="do not corrupt one world with NaN per cycle")
    s.add_argument("--json", action="store_true")
    s.add_argument("--out", default=None)
    s.add_argument("--quiet", action="store_true")
    c = targets.add_parser(
        "cql", help="offline (CQL, BC) gradient updates/s on a synthetic coffee-shaped batch",
        description="Times CQL and BC updates with an offline preset's networks and batch size on synthetic "
                    "74-observation / 18-action transitions, at each torch thread count (medians of repeats).",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    c.add_argument("--preset", default="cpu", help="mixline/configs/offline preset")
    c.add_argument("--set", dest="sets", action="append", default=[], metavar="cql.KEY=VALUE")
    c.add_argument("--threads", type=int, nargs="+", default=[1, 2], help="torch thread counts")
    c.add_argument("--seconds", type=float, default=5.0, help="timed seconds per measurement")
    c.add_argument("--warmup", type=int, default=5, help="untimed updates first")
    c.add_argument("--repeats", type=int, default=3)
    c.add_argument("--algos", default="cql,bc", help="comma-separated: cql, iql, bc")
    c.add_argument("--against", action="append", default=[], metavar="cql.KEY=VALUE",
                   help="time the --set configuration against it plus these overrides, interleaved in one process "
                        "(--repeats rounds of --seconds each), and report their ratio")
    c.add_argument("--json", action="store_true")
    c.add_argument("--out", default=None)
    c.add_argument("--quiet", action="store_true")
    lim = targets.add_parser(
        "limits", help="worst excess of the Pandas' joints past their published ranges under random actions",
        description="Steps coffee envs with uniform random actions (both arms flail into the table, the shelves, "
                    "the objects and each other) and records, after every control step, how far each joint is "
                    "past the published Panda range (REFERENCE.md section 4). Bars: arm joints 0.01 rad, "
                    "fingers 2 mm; exit status 1 when a bar is missed.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    lim.add_argument("--task", default="coffee/grasp_lift")
    lim.add_argument("--num-envs", type=int, default=16)
    lim.add_argument("--steps", type=int, default=300)
    lim.add_argument("--seeds", type=int, default=8, help="runs per gripper mode, seeds 0..N-1")
    lim.add_argument("--json", action="store_true")
    lim.add_argument("--out", default=None)
    lim.add_argument("--quiet", action="store_true")
    p.set_defaults(run=run)


def _emit(args, result: dict, table: str) -> int:
    from mixline.train.provenance import current

    # the command line, commit and machine that measured it
    result = {**result, "provenance": {**current(), "argv": ["mixline", *getattr(args, "argv", [])]}}
    text = json.dumps(result, indent=2)
    if args.out:
        from mixline.data.atomic import atomic_write_text
        atomic_write_text(args.out, text + "\n")
    print(text if args.json else table)
    return 0


def run(args) -> int:
    if args.out and Path(args.out).is_dir():
        raise ConfigError(f"--out {args.out} is a directory; give a file name")

    def log(msg: str) -> None:
        if not args.quiet:
            print(msg, file=sys.stderr, flush=True)

    if args.bench_target == "ppo":
        return _run_ppo(args, log)
    if args.bench_target == "soak":
        return _run_soak(args, log)
    if args.bench_target == "cql":
        return _run_cql(args, log)
    if args.bench_target == "limits":
        return _run_limits(args)
    if args.bench_target != "env":  # argparse restricts the choices; kept for direct callers
        raise ConfigError(f"unknown bench target '{args.bench_target}'")
    from mixline.bench.env_throughput import BenchConfig, format_table, run_benchmark
    from mixline.train.config import parse_sets

    sets = parse_sets(args.sets)
    if set(sets) - {"env"}:
        raise ConfigError("bench env --set takes env.KEY=VALUE only")
    cfg = BenchConfig(task=args.task, num_envs=args.num_envs, threads=args.threads, seconds=args.seconds,
                      repeats=args.repeats, warmup_steps=args.warmup, slice_seconds=args.slice,
                      seed=args.seed, env=tuple(sorted(sets.get("env", {}).items())))
    cfg.validate()
    result = run_benchmark(cfg, log=None if args.quiet else log)
    if args.json:
        log(format_table(result))
    return _emit(args, result, format_table(result))


def _run_ppo(args, log) -> int:
    if args.repeats < 1 or any(t < 1 for t in args.threads) or args.train_iterations < 0:
        raise ConfigError("--repeats and --threads must be >= 1, --train-iterations >= 0")
    from mixline.bench.ppo_learner import run_benchmark

    r = run_benchmark(args.task, args.preset, args.sets, args.threads, args.repeats, args.train_iterations, log)
    lines = [f"PPO update, {r['horizon']}x{r['num_envs']} samples, {r['epochs']} epochs x {r['minibatches']} "
             f"minibatches, hidden {r['hidden']} ({'shared' if r['shared'] else 'separate'} actor/critic):"]
    lines += [f"  {u['threads']} thread(s): {u['update_s_median']:.3f} s per update, "
              f"{u['samples_per_s']:.0f} samples/s, "
              f"{u['fraction_of_matmul_bound']:.2f} of its matmul bound ({u['matmul_bound_s']:.3f} s)"
              for u in r["update"]]
    if "training" in r:
        t = r["training"]
        lines.append(f"training ({t['iterations_timed']} iterations): sim {100 * t['sim_fraction']:.1f}%, learn "
                     f"{100 * t['learn_fraction']:.1f}%, other {100 * t['other_fraction']:.1f}%, "
                     f"{t['env_steps_per_s']:.0f} env steps/s = {t['train_over_raw']:.2f} of raw MuJoCo on the same "
                     f"worlds ({', '.join(f'{x:.0f}' for x in t['raw_env_steps_per_s'])} steps/s)")
    return _emit(args, r, "\n".join(lines))


def _run_cql(args, log) -> int:
    algos = tuple(a.strip() for a in args.algos.split(",") if a.strip())
    if not algos or set(algos) - {"cql", "cql_bc", "cql_awr", "iql", "bc"}:
        raise ConfigError(f"--algos takes cql, cql_bc, cql_awr, iql and/or bc, got {args.algos!r}")
    if args.seconds <= 0 or args.repeats < 1 or args.warmup < 0 or any(t < 1 for t in args.threads):
        raise ConfigError("--seconds must be > 0, --repeats and --threads >= 1, --warmup >= 0")
    from mixline.bench.cql_update import format_against, format_table, run_against, run_benchmark

    if args.against:
        r = run_against(args.preset, args.sets, args.against, args.threads, args.seconds, args.warmup, args.repeats,
                        algos, log)
        return _emit(args, r, format_against(r))
    r = run_benchmark(args.preset, args.sets, args.threads, args.seconds, args.warmup, args.repeats, algos, log)
    return _emit(args, r, format_table(r))


def _run_soak(args, log) -> int:
    from mixline.bench.soak import format_table, run_soak
    from mixline.envs.registry import REGISTRY

    tasks = [t.strip() for t in args.tasks.split(",") if t.strip()]
    unknown = [t for t in tasks if t not in REGISTRY]
    if unknown or not tasks:
        raise ConfigError(f"--tasks: unknown task(s) {unknown}; registered: {sorted(REGISTRY)}")
    if args.num_envs < 1 or args.steps < 1 or not 0 <= args.warmup_cycles < args.cycles:
        raise ConfigError("--num-envs and --steps must be >= 1 and 0 <= --warmup-cycles < --cycles")
    r = run_soak(tasks, args.num_envs, args.cycles, args.steps, args.warmup_cycles, args.seed, log,
                 inject=not args.no_inject)
    _emit(args, r, format_table(r))
    return 0 if r["passed"] else 1


def _run_limits(args) -> int:
    from mixline.bench.joint_limits import format_table, run_check
    from mixline.envs.registry import REGISTRY

    if args.task not in REGISTRY or not args.task.startswith("coffee/"):
        raise ConfigError(f"--task must be a coffee task, got {args.task!r}")
    if args.num_envs < 1 or args.steps < 1 or args.seeds < 1:
        raise ConfigError("--num-envs, --steps and --seeds must be >= 1")
    r = run_check(args.task, args.num_envs, args.steps, seeds=tuple(range(args.seeds)))
    from mixline.bench.env_throughput import machine_info
    r["machine"] = machine_info()
    _emit(args, r, format_table(r))
    return 0 if r["passed"] else 1
