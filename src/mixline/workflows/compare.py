"""Offline algorithms compared on datasets: `compare_offline(CompareSpec(...)) -> dict`.

Every (dataset, algorithm, seed) is learned one after another and its final policy evaluated on
the same whole-task episodes (one evaluation seed for all); per dataset the result gives the data's
own success, each algorithm's mean success over seeds with its 95% t-interval, and Welch's t-test of
the best offline-RL algorithm against the best imitation baseline (BC, filtered BC). A finished
run (its eval.json) is skipped, an interrupted one resumed: the same command continues.

Algorithms are the offline ones (`mixline offline --algo`) or NAME=ALGO, a named variant with its
own overrides (`algo_sets` "NAME:KEY=VALUE", e.g. `cql_abs=cql` with `cql_abs:cql.success=absorbing`).
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from mixline.config import ConfigError
from mixline.workflows._log import stderr_log
from mixline.workflows.ablation import named_sets, parse_named
from mixline.workflows.offline import ALGOS, IMITATION

EVAL_FILE = "eval.json"


@dataclass(frozen=True)
class CompareSpec:
    datasets: tuple  # dataset folders, each PATH or NAME=PATH
    algos: str = "iql,cql,cql_bc,bc,filtered_bc"  # comma-separated ALGO or NAME=ALGO
    seeds: int = 3  # training seeds per algorithm: first_seed, +1, ...
    first_seed: int = 0
    preset: str = "cpu"  # offline preset
    sets: tuple = ()  # offline overrides for every run ("section.key=value")
    algo_sets: tuple = ()  # "NAME:section.key=value" for one algorithm's runs
    episodes: int = 256
    eval_seed: int = 1001
    out: str = "runs/compare"
    json_path: str | None = None
    command: str = ""
    quiet: bool = False


def _datasets(items) -> dict[str, Path]:
    out: dict[str, Path] = {}
    for item in items:
        name, _, path = item.rpartition("=")
        path = Path(path)
        name = name or path.name
        if not path.is_dir() or name in out:
            raise ConfigError(f"compare: dataset {item!r} is not a dataset folder (or its name repeats)")
        out[name] = path
    if not out:
        raise ConfigError("compare: no dataset given")
    return out


def data_success(path) -> tuple[float, int]:
    """The share of the dataset's episodes that reached success, and their number."""
    import numpy as np

    from mixline.data.dataset import load_flat
    flat = load_flat(path)
    episodes = np.unique(flat["episode"])
    return float(len(np.unique(flat["episode"][flat["success"]])) / len(episodes)), int(len(episodes))


def compare_offline(spec: CompareSpec) -> dict:
    from mixline.data.atomic import atomic_write_text
    from mixline.report.ablation import mean_ci, welch
    from mixline.train.provenance import current
    from mixline.workflows.evaluate import EvalSpec, evaluate
    from mixline.workflows.offline import OfflineSpec, learn_offline

    log = stderr_log(spec.quiet)
    datasets = _datasets(spec.datasets)
    algos = parse_named(spec.algos, ALGOS, "compare --algos")
    per_algo = named_sets(spec.algo_sets, algos, "compare: {item!r} must be --algo-set NAME:KEY=VALUE")
    if spec.seeds < 1 or spec.episodes < 1:
        raise ConfigError(f"compare: --seeds and --episodes must be >= 1, got {spec.seeds}, {spec.episodes}")
    result = {"command": spec.command, "preset": spec.preset, "eval_seed": spec.eval_seed,
              "eval_episodes": spec.episodes, "datasets": {}}
    for dname, dpath in datasets.items():
        rate, n_eps = data_success(dpath)
        runs = []
        for name, algo in algos.items():
            for s in range(spec.first_seed, spec.first_seed + spec.seeds):
                d = Path(spec.out) / dname / name / f"s{s}"
                ev_path = d / EVAL_FILE
                if not ev_path.is_file():
                    log(f"[compare] {dname} {name} seed {s}")
                    if (d / "checkpoints" / "latest.pt").exists():
                        ospec = OfflineSpec(run_dir=str(d), resume=True, quiet=True)
                    else:
                        ospec = OfflineSpec(dataset=str(dpath), algo=algo, preset=spec.preset, run_dir=str(d),
                                            sets=(f"run.seed={s}", *spec.sets, *per_algo[name]), quiet=True)
                    res = learn_offline(ospec)
                    if res.stop == "interrupted":  # saved, resumable
                        raise ConfigError(f"compare: learning in {d} was interrupted; run the same command "
                                          "again to continue")
                    ev = evaluate(EvalSpec(str(d), task="coffee/full", episodes=spec.episodes,
                                           num_envs=min(64, spec.episodes), seed=spec.eval_seed, quiet=True))
                    atomic_write_text(ev_path, json.dumps({**ev.to_dict(), "offline": res.to_dict()}))
                ev = json.loads(ev_path.read_text())
                runs.append({"algo": name, "learner": algo, "seed": s, "run_dir": str(d),
                             "success": ev["success_rate"], "success_ci95": ev["success_ci95"],
                             "updates": ev["offline"]["updates"], "wall_s": ev["offline"]["wall_clock_s"],
                             "diagnostics": {k: v for k, v in ev["offline"]["last"].items()
                                             if k.startswith(("diag/", "cql/"))}})
        summary = {}
        for name in algos:
            xs = [r["success"] for r in runs if r["algo"] == name]
            m, lo, hi = mean_ci(xs, rate=True)
            summary[name] = {"mean": m, "ci95": [lo, hi], "per_seed": xs}
        entry = {"path": str(dpath), "data_success": rate, "data_episodes": n_eps, "runs": runs,
                 "summary": summary, "test": _best_against_imitation(algos, summary, welch)}
        result["datasets"][dname] = entry
    result["provenance"] = current()
    if spec.json_path:
        atomic_write_text(Path(spec.json_path), json.dumps(result, indent=1) + "\n")
    return result


def _best_against_imitation(algos: dict, summary: dict, welch) -> dict | None:
    """Welch's t-test of the best offline-RL algorithm (by mean) against the best imitation one."""
    rl = [n for n, a in algos.items() if a not in IMITATION]
    im = [n for n, a in algos.items() if a in IMITATION]
    if not rl or not im:
        return None
    best_rl = max(rl, key=lambda n: summary[n]["mean"])
    best_im = max(im, key=lambda n: summary[n]["mean"])
    a, b = summary[best_im]["per_seed"], summary[best_rl]["per_seed"]
    t, df, p = welch(a, b) if len(a) > 1 and len(b) > 1 else (float("nan"),) * 3
    diff = summary[best_rl]["mean"] - summary[best_im]["mean"]
    return {"offline_rl": best_rl, "imitation": best_im, "difference": diff, "t": t, "dof": df, "p": p}


def table(result: dict) -> str:
    """Markdown: per dataset the data's success, each algorithm's mean success and interval, the test."""
    lines = ["| dataset | data success | algorithm | seeds | success, mean (95% CI) | per seed |",
             "|---|---|---|---|---|---|"]
    tests = []
    for dname, e in result["datasets"].items():
        for name, s in e["summary"].items():
            per = ", ".join(f"{100 * x:.1f}" for x in s["per_seed"])
            lines.append(f"| {dname} | {100 * e['data_success']:.1f}% | {name} | {len(s['per_seed'])} | "
                         f"{100 * s['mean']:.1f}% ({100 * s['ci95'][0]:.1f} to {100 * s['ci95'][1]:.1f}) | {per} |")
        t = e["test"]
        if t:
            tests.append(f"| {dname} | {t['offline_rl']} − {t['imitation']} | {100 * t['difference']:+.1f} points | "
                         f"t = {t['t']:.2f}, {t['dof']:.1f} d.o.f., p = {t['p']:.2g} |")
    if tests:
        lines += ["", "| dataset | best offline RL − best imitation | difference | Welch's t-test |",
                  "|---|---|---|---|", *tests]
    return "\n".join(lines)
