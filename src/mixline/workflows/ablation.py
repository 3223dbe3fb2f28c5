"""Train every (task, arm, seed) of an ablation one after another, evaluate the final policies,
and draw the curves and the table: `run_ablation(AblationSpec(...)) -> AblationResult`.

A finished run (its done.json) is kept and skipped, an interrupted one resumed with any new budget
(run.max_iterations / max_minutes / stop_success). Arms are ALGO (ppo, ppo_cql) or NAME=ALGO, a
named variant with its own overrides and run folders.
"""
from __future__ import annotations

import dataclasses
import json
import re
from dataclasses import dataclass, field
from pathlib import Path

from mixline.config import ConfigError
from mixline.workflows._log import stderr_log

ALIASES = {"ant": "locomotion/ant", "humanoid": "locomotion/humanoid"}
ALGOS = ("ppo", "ppo_cql")


@dataclass(frozen=True)
class AblationSpec:
    tasks: tuple = ("locomotion/ant", "locomotion/humanoid", "coffee/grasp_lift")  # aliases ant, humanoid
    arms: str = "ppo,ppo_cql"  # comma-separated ALGO or NAME=ALGO
    seeds: int = 3  # training seeds per cell: first_seed, +1, ...
    first_seed: int = 0
    preset: str = "cpu"
    sets: tuple = ()  # training overrides for every run
    task_sets: tuple = ()  # "TASK:KEY=VALUE"
    arm_sets: tuple = ()  # "ARM:KEY=VALUE"
    datasets: tuple = ()  # "TASK=PATH": D of TASK's ppo_cql runs
    eval_episodes: int = 0  # evaluate each finished run's final policy over this many episodes (0: none)
    eval_seed: int = 1000
    report_only: bool = False  # train nothing: curves and table of the finished runs
    out: str = "runs/ablation"
    json_path: str | None = None  # also write every run's figures here
    command: str = ""  # the command line, recorded in the JSON
    quiet: bool = False


@dataclass(frozen=True)
class AblationResult:
    stop: str  # "done" or "interrupted" (a run was stopped by a signal: saved, resumable)
    plot: str | None = None
    table: str | None = None
    markdown: str = ""
    runs: dict = field(default_factory=dict)  # task -> arm -> [run folders]

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def run_ablation(spec: AblationSpec) -> AblationResult:
    from mixline.data.atomic import atomic_write_text
    from mixline.envs.registry import REGISTRY
    from mixline.report.ablation import EVAL_FILE, plot, table
    from mixline.workflows.evaluate import EvalSpec, evaluate
    from mixline.workflows.training import RESUME_KEYS, TrainSpec, train

    log = stderr_log(spec.quiet)
    tasks = [ALIASES.get(t.strip(), t.strip()) for t in spec.tasks if t.strip()]
    bad = [t for t in tasks if t not in REGISTRY]
    if bad or not tasks or spec.seeds < 1:
        raise ConfigError(f"ablation: unknown task(s) {bad} or --seeds < 1 (tasks: {sorted(REGISTRY)})")
    arms = parse_arms(spec.arms)  # {arm name: algo}; runs live under the arm's name
    if spec.eval_episodes < 0:
        raise ConfigError(f"ablation: --eval-episodes must be >= 0, got {spec.eval_episodes}")
    overrides = run_overrides(list(spec.sets), list(spec.task_sets), list(spec.datasets), tasks, arms,
                              spec.arm_sets)
    out = Path(spec.out)
    runs: dict = {t: {a: [] for a in arms} for t in tasks}
    wall: dict = {}
    for t in tasks:
        for a in arms:
            for s in range(spec.first_seed, spec.first_seed + spec.seeds):
                d = out / t.replace("/", "_") / a / f"s{s}"
                done = d / "done.json"
                if spec.report_only and not done.is_file():
                    continue
                if not done.is_file():
                    log(f"[ablation] {t} {a} seed {s}")
                    if (d / "checkpoints" / "latest.pt").exists():
                        # a resumed run keeps its config except the budget keys, which may be raised
                        budget = tuple(kv for kv in overrides[t, a] if kv.partition("=")[0].strip() in RESUME_KEYS)
                        tspec = TrainSpec(run_dir=str(d), resume=True, sets=budget, quiet=True)
                    else:
                        tspec = TrainSpec(task=t, preset=spec.preset, algo=arms[a], run_dir=str(d), quiet=True,
                                          sets=(f"run.seed={s}", *overrides[t, a]))
                    result = train(tspec)
                    if result.stop == "interrupted":  # signalled: saved, resumable, not finished
                        stderr_log(False)(f"[ablation] interrupted in {d}; run the same command again to resume")
                        return AblationResult(stop="interrupted")
                    atomic_write_text(done, json.dumps(result.to_dict()))
                if spec.eval_episodes and not (d / EVAL_FILE).is_file():
                    log(f"[ablation] evaluating {d}")
                    ev = evaluate(EvalSpec(str(d), episodes=spec.eval_episodes, num_envs=min(64, spec.eval_episodes),
                                           seed=spec.eval_seed, quiet=True))
                    atomic_write_text(d / EVAL_FILE, json.dumps(ev.to_dict()))
                wall[str(d)] = json.loads(done.read_text())["wall_clock_s"]
                runs[t][a].append(d)
    # report_only: cells without a finished run are left out
    runs = {t: {a: dirs for a, dirs in cells.items() if dirs} for t, cells in runs.items()}
    runs = {t: cells for t, cells in runs.items() if cells}
    if not runs:
        raise ConfigError(f"ablation --report-only: no finished run under {out}")
    png = plot(runs, out / "ablation.png")
    md = table(runs, wall)
    atomic_write_text(out / "ablation.md", md + "\n")
    if spec.json_path:
        atomic_write_text(Path(spec.json_path), json.dumps(runs_json(runs, spec), indent=1) + "\n")
    listed = {t: {a: [str(d) for d in dirs] for a, dirs in cells.items()} for t, cells in runs.items()}
    return AblationResult(stop="done", plot=str(png), table=str(out / "ablation.md"), markdown=md, runs=listed)


def runs_json(runs: dict, spec: AblationSpec) -> dict:
    """Every finished run's figures (its done.json, training, and eval.json, final evaluation), and
    per arm the evaluations' success with its interval and Welch's tests between arms."""
    from mixline.report.ablation import (
        EVAL_FILE,
        constraint_summary,
        first_reaching,
        heldout_curve,
        phase_history,
        success_summary,
        trained_with,
    )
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
                             "heldout_best": done.get("heldout_best"), "warm_start": done.get("warm_start"),
                             "heldout_curve": [[int(x), float(y)] for x, y in zip(*heldout_curve(d))],
                             "reached_90": first_reaching(d, 0.9), "phases": phase_history(d),
                             "constraint": constraint_summary(d), "trained_with": trained_with(d)})
    return {"command": spec.command, "preset": spec.preset, "provenance": current(),
            "runs": rows, **success_summary(rows)}


def merge_ablations(sources: list[str], json_path: str, command: str = "") -> dict:
    """One ablation JSON from the `--json` files of several `mixline ablation` commands (e.g. seeds
    trained in different sessions), each source `PATH` or `PATH:ARM,ARM` (only those arms' runs):
    their runs, the success summary and Welch tests recomputed over all of them, and the held-out
    curves drawn per arm next to it (`json_path` with .png). A (task, arm, seed) found twice is refused."""
    from mixline.data.atomic import atomic_write_text
    from mixline.report.ablation import plot_heldout_rows, success_summary
    from mixline.train.provenance import current
    rows, merged, seen = [], [], {}
    for src in sources:
        path, _, only = src.partition(":")
        try:
            d = json.loads(Path(path).read_text())
        except (OSError, ValueError) as e:
            raise ConfigError(f"ablation --merge: cannot read {path}: {e}") from None
        if not isinstance(d, dict) or not isinstance(d.get("runs"), list):
            raise ConfigError(f"ablation --merge: {path} is not an ablation JSON (no 'runs' list)")
        arms = [a.strip() for a in only.split(",") if a.strip()]
        missing = [a for a in arms if a not in {r.get("arm") for r in d["runs"]}]
        if missing:
            raise ConfigError(f"ablation --merge: {path} has no run of arm(s) {missing}")
        taken = [r for r in d["runs"] if not arms or r.get("arm") in arms]
        for r in taken:
            key = (r.get("task"), r.get("arm"), r.get("seed"))
            if key in seen:
                raise ConfigError(f"ablation --merge: task {key[0]} arm {key[1]} seed {key[2]} is in both "
                                  f"{seen[key]} and {path}")
            seen[key] = path
        rows += taken
        merged.append({"path": path, "arms": arms or None, "runs": len(taken), "command": d.get("command"),
                       "git_commit": d.get("provenance", {}).get("git_commit"), "preset": d.get("preset")})
    if not rows:
        raise ConfigError("ablation --merge: no runs in the files given")
    tasks, arms = (list(dict.fromkeys(r[k] for r in rows)) for k in ("task", "arm"))
    rows.sort(key=lambda r: (tasks.index(r["task"]), arms.index(r["arm"]), r.get("seed") or 0))
    presets = sorted({str(m["preset"]) for m in merged})
    out = {"command": command, "preset": presets[0] if len(presets) == 1 else presets, "provenance": current(),
           "merged_from": merged, "runs": rows, **success_summary(rows)}
    atomic_write_text(Path(json_path), json.dumps(out, indent=1) + "\n")
    out["plot"] = str(plot_heldout_rows(rows, Path(json_path).with_suffix(".png")))
    return out


def parse_arms(spec: str) -> dict[str, str]:
    """{arm name: algo} from "ppo,ppo_cql,placebo=ppo_cql" (a bare ALGO is its own name)."""
    return parse_named(spec, ALGOS, "ablation --algos")


def parse_named(spec: str, known: tuple[str, ...], what: str) -> dict[str, str]:
    """{name: algo} from "a,b,name=a" (a bare ALGO is its own name); ALGO one of `known`."""
    out: dict[str, str] = {}
    for item in (x.strip() for x in spec.split(",") if x.strip()):
        name, _, algo = item.rpartition("=")
        name, algo = name.strip() or algo.strip(), algo.strip()
        if algo not in known or name in out or not re.fullmatch(r"[A-Za-z0-9_.-]+", name):
            raise ConfigError(f"{what}: item {item!r}: each is ALGO or NAME=ALGO with ALGO one of {list(known)} "
                              "and a unique NAME of letters, digits, '_', '.', '-'")
        out[name] = algo
    if not out:
        raise ConfigError(f"{what}: no algorithm named")
    return out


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
    for arm, kvs in named_sets(arm_sets, arms, "ablation: {item!r} must be --arm-set ARM:KEY=VALUE").items():
        for t in tasks:
            out[t, arm].extend(kvs)
    return out


def named_sets(items, names, form: str) -> dict[str, list[str]]:
    """{name: [KEY=VALUE, ...]} from "NAME:KEY=VALUE" items, NAME one of `names`; `form` (with
    {item}) is the error for a malformed one."""
    out: dict[str, list[str]] = {n: [] for n in names}
    for item in items:
        name, found, kv = item.partition(":")
        if not found or "=" not in kv or name.strip() not in out:
            raise ConfigError(form.format(item=item) + f" with the name one of {list(out)}")
        out[name.strip()].append(kv)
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
