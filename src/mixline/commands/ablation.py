"""`mixline ablation`: PPO vs CQL+PPO (and named variants of either) over tasks and seeds, curves
and a table."""
from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

from mixline.config import ConfigError

ALIASES = {"ant": "locomotion/ant", "humanoid": "locomotion/humanoid"}
ALGOS = ("ppo", "ppo_cql")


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
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(run=run)


def run(args) -> int:
    from mixline.commands.train import RESUME_KEYS
    from mixline.data.atomic import atomic_write_text
    from mixline.envs.registry import REGISTRY
    from mixline.pipeline import _cli
    from mixline.report.ablation import EVAL_FILE, plot, table

    tasks = [ALIASES.get(t.strip(), t.strip()) for t in args.tasks.split(",") if t.strip()]
    bad = [t for t in tasks if t not in REGISTRY]
    if bad or not tasks or args.seeds < 1:
        raise ConfigError(f"ablation: unknown task(s) {bad} or --seeds < 1 (tasks: {sorted(REGISTRY)})")
    arms = parse_arms(args.algos)  # {arm name: algo}; runs live under the arm's name
    if args.eval_episodes < 0:
        raise ConfigError(f"ablation: --eval-episodes must be >= 0, got {args.eval_episodes}")
    overrides = run_overrides(args.sets, args.task_sets, args.datasets, tasks, arms, args.arm_sets)
    out = Path(args.out)
    runs: dict = {t: {a: [] for a in arms} for t in tasks}
    wall: dict = {}
    for t in tasks:
        for a in arms:
            for s in range(args.first_seed, args.first_seed + args.seeds):
                d = out / t.replace("/", "_") / a / f"s{s}"
                done = d / "done.json"
                if args.report_only and not done.is_file():
                    continue
                if not done.is_file():
                    if not args.quiet:
                        print(f"[ablation] {t} {a} seed {s}", file=sys.stderr, flush=True)
                    sets = [x for kv in overrides[t, a] for x in ("--set", kv)]
                    # a resumed run keeps its config except the budget keys, which may be raised
                    budget = [x for kv in overrides[t, a] if kv.partition("=")[0].strip() in RESUME_KEYS
                              for x in ("--set", kv)]
                    argv = (["train", "--run-dir", str(d), "--resume", "--quiet", *budget]
                            if (d / "checkpoints" / "latest.pt").exists() else
                            ["train", "--task", t, "--preset", args.preset, "--algo", arms[a], "--run-dir", str(d),
                             "--quiet", "--set", f"run.seed={s}", *sets])
                    result = _cli(argv, interruptible=True)
                    if result.get("stop") == "interrupted":  # signalled: saved, resumable, not finished
                        print(f"[ablation] interrupted in {d}; run the same command again to resume",
                              file=sys.stderr, flush=True)
                        return 130
                    atomic_write_text(done, json.dumps(result))
                if args.eval_episodes and not (d / EVAL_FILE).is_file():
                    if not args.quiet:
                        print(f"[ablation] evaluating {d}", file=sys.stderr, flush=True)
                    result = _cli(["eval", str(d), "--episodes", str(args.eval_episodes), "--num-envs",
                                   str(min(64, args.eval_episodes)), "--seed", str(args.eval_seed), "--json",
                                   "--quiet"])
                    atomic_write_text(d / EVAL_FILE, json.dumps(result))
                wall[str(d)] = json.loads(done.read_text())["wall_clock_s"]
                runs[t][a].append(d)
    # --report-only: cells without a finished run are left out
    runs = {t: {a: dirs for a, dirs in cells.items() if dirs} for t, cells in runs.items()}
    runs = {t: cells for t, cells in runs.items() if cells}
    if not runs:
        raise ConfigError(f"ablation --report-only: no finished run under {out}")
    png = plot(runs, out / "ablation.png")
    md = table(runs, wall)
    atomic_write_text(out / "ablation.md", md + "\n")
    if args.json:
        atomic_write_text(Path(args.json), json.dumps(runs_json(runs, args), indent=1) + "\n")
    print(md if not args.quiet else json.dumps({"plot": str(png), "table": str(out / "ablation.md")}))
    return 0


def runs_json(runs: dict, args) -> dict:
    """Every finished run's figures: its done.json (training) and eval.json (final evaluation)."""
    from mixline.report.ablation import EVAL_FILE
    from mixline.train.provenance import current
    rows = []
    for task, cells in runs.items():
        for arm, dirs in cells.items():
            for d in dirs:
                done = json.loads((d / "done.json").read_text())
                ev = json.loads((d / EVAL_FILE).read_text()) if (d / EVAL_FILE).is_file() else {}
                cfg = json.loads((d / "config.json").read_text()) if (d / "config.json").is_file() else {}
                rows.append({"task": task, "arm": arm, "seed": cfg.get("run", {}).get("seed"), "run_dir": str(d),
                             "success": ev.get("success_rate"), "success_ci95": ev.get("success_ci95"),
                             "eval_episodes": ev.get("episodes"), "eval_seed": ev.get("seed"),
                             "eval_failures": ev.get("failures"), "stop": done.get("stop"),
                             "iterations": done.get("iterations"), "env_steps": done.get("env_steps"),
                             "wall_clock_s": done.get("wall_clock_s"),
                             "train_success_rolling": done.get("rolling_success"),
                             "heldout_best": done.get("heldout_best"), "warm_start": done.get("warm_start")})
    return {"command": "mixline " + " ".join(args.argv), "preset": args.preset, "provenance": current(),
            "runs": rows}


def parse_arms(spec: str) -> dict[str, str]:
    """{arm name: algo} from "ppo,ppo_cql,placebo=ppo_cql" (a bare ALGO is its own name)."""
    arms: dict[str, str] = {}
    for item in (x.strip() for x in spec.split(",") if x.strip()):
        name, _, algo = item.rpartition("=")
        name = name.strip() or algo.strip()
        algo = algo.strip()
        if algo not in ALGOS or name in arms or not re.fullmatch(r"[A-Za-z0-9_.-]+", name):
            raise ConfigError(f"ablation: --algos item {item!r}: an arm is ALGO or NAME=ALGO with ALGO one of "
                              f"{list(ALGOS)} and a unique NAME of letters, digits, '_', '.', '-'")
        arms[name] = algo
    if not arms:
        raise ConfigError("ablation: --algos names no arm")
    return arms


def run_overrides(sets: list[str], task_sets: list[str], datasets: list[str], tasks: list[str],
                  arms: dict[str, str], arm_sets: list[str] | tuple[str, ...] = ()) -> dict[tuple[str, str], list[str]]:
    """{(task, arm): [KEY=VALUE, ...]}: `sets` for every run, "TASK:KEY=VALUE" for TASK's runs,
    "TASK=PATH" as ppo.cql_dataset of TASK's runs of ppo_cql arms, "ARM:KEY=VALUE" for ARM's runs
    (applied last, so an arm's own setting wins)."""
    out = {(t, a): list(sets) for t in tasks for a in arms}
    for t, kv in _per_task(task_sets, ":", tasks, "--task-set TASK:KEY=VALUE"):
        for a in arms:
            out[t, a].append(kv)
    for t, path in _per_task(datasets, "=", tasks, "--dataset TASK=PATH"):
        for a, algo in arms.items():
            if algo == "ppo_cql":
                out[t, a].append(f"ppo.cql_dataset={path}")
    for item in arm_sets:
        arm, found, kv = item.partition(":")
        if not found or "=" not in kv or arm.strip() not in arms:
            raise ConfigError(f"ablation: {item!r} must be --arm-set ARM:KEY=VALUE with ARM one of {list(arms)}")
        for t in tasks:
            out[t, arm.strip()].append(kv)
    return out


def _per_task(items: list[str], sep: str, tasks: list[str], form: str) -> list[tuple[str, str]]:
    """[(task, value)] from "TASK<sep>VALUE" items, TASK one of `tasks` (aliases allowed)."""
    out = []
    for item in items:
        task, found, value = item.partition(sep)
        task = ALIASES.get(task.strip(), task.strip())
        if not found or not value or task not in tasks:
            raise ConfigError(f"ablation: {item!r} must be {form} with TASK one of {tasks}")
        out.append((task, value))
    return out
