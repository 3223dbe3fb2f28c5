"""Offline algorithms compared on datasets: `compare_offline(CompareSpec(...)) -> dict`.

Every (dataset, algorithm, seed) is learned one after another and its final policy evaluated on
the same whole-task episodes (one evaluation seed for all); per dataset the result gives the data's
own success, each algorithm's mean success over seeds with its 95% t-interval, and Welch's t-test of
the best offline-RL algorithm against the best imitation baseline (BC, filtered BC). A finished
run (its eval.json) is skipped, an interrupted one resumed: the same command continues. With
`jobs` > 1 the pending runs are learned that many at a time, in worker processes that share the
machine's cores (torch and physics threads: cores // jobs each); the result is the same JSON.
SIGTERM or SIGINT to the command stops the runs in progress (they save) and starts no more.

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
    jobs: int = 1  # runs learned at once (worker processes; cores // jobs threads each)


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

    log = stderr_log(spec.quiet)
    datasets = _datasets(spec.datasets)
    algos = parse_named(spec.algos, ALGOS, "compare --algos")
    per_algo = named_sets(spec.algo_sets, algos, "compare: {item!r} must be --algo-set NAME:KEY=VALUE")
    if spec.seeds < 1 or spec.episodes < 1:
        raise ConfigError(f"compare: --seeds and --episodes must be >= 1, got {spec.seeds}, {spec.episodes}")
    if spec.jobs < 1:
        raise ConfigError(f"compare: --jobs must be >= 1, got {spec.jobs}")
    seeds = range(spec.first_seed, spec.first_seed + spec.seeds)
    runs_of = {(dname, name, s): Path(spec.out) / dname / name / f"s{s}"
               for dname in datasets for name in algos for s in seeds}
    pending = [RunJob(str(datasets[dname]), algos[name], str(d), spec.preset,
                      (f"run.seed={s}", *spec.sets, *per_algo[name]), spec.episodes, spec.eval_seed,
                      f"{dname} {name} seed {s}")
               for (dname, name, s), d in runs_of.items() if not (d / EVAL_FILE).is_file()]
    _learn_all(pending, spec.jobs, log)
    result = {"command": spec.command, "preset": spec.preset, "eval_seed": spec.eval_seed,
              "eval_episodes": spec.episodes, "datasets": {}}
    for dname, dpath in datasets.items():
        rate, n_eps = data_success(dpath)
        runs = []
        for name, algo in algos.items():
            for s in seeds:
                d = runs_of[(dname, name, s)]
                ev = json.loads((d / EVAL_FILE).read_text())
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


@dataclass(frozen=True)
class RunJob:
    """One (dataset, algorithm, seed) of a comparison: learn (or resume) it, evaluate its policy."""
    dataset: str
    algo: str
    run_dir: str
    preset: str
    sets: tuple
    episodes: int
    eval_seed: int
    label: str
    threads: int = 0  # torch and physics threads; 0: as the process has them


def learn_and_evaluate(job: RunJob) -> float:
    """Learns the run (resuming an interrupted one), evaluates its final policy, writes eval.json;
    returns the success rate. Module-level, so worker processes can run it."""
    import torch

    from mixline.data.atomic import atomic_write_text
    from mixline.workflows.evaluate import EvalSpec, evaluate
    from mixline.workflows.offline import OfflineSpec, learn_offline

    if job.threads:
        torch.set_num_threads(job.threads)  # learn_offline keeps it where run.threads is 0
    d = Path(job.run_dir)
    if (d / "checkpoints" / "latest.pt").exists():
        ospec = OfflineSpec(run_dir=str(d), resume=True, quiet=True)
    else:
        ospec = OfflineSpec(dataset=job.dataset, algo=job.algo, preset=job.preset, run_dir=str(d), sets=job.sets,
                            quiet=True)
    res = learn_offline(ospec)
    if res.stop == "interrupted":  # saved, resumable
        raise ConfigError(f"compare: learning in {d} was interrupted; run the same command again to continue")
    ev = evaluate(EvalSpec(str(d), task="coffee/full", episodes=job.episodes, num_envs=min(64, job.episodes),
                           seed=job.eval_seed, threads=job.threads, quiet=True))
    atomic_write_text(d / EVAL_FILE, json.dumps({**ev.to_dict(), "offline": res.to_dict()}))
    return ev.success_rate


def _learn_in_worker(job: RunJob) -> None:
    """A worker process's whole life: one run; a failure leaves a one-line error and exit status 1."""
    import sys
    try:
        learn_and_evaluate(job)
    except ConfigError as err:
        print(f"mixline compare: {err}", file=sys.stderr)
        sys.exit(1)


def _tell_to_stop(running: dict, told: set) -> None:
    """SIGTERM, once, to each running run: it finishes its update and saves. Once only: a run that has
    left its training loop saves under the default handler, which a second signal would kill."""
    for proc, _ in running.values():
        if proc.pid not in told:
            proc.terminate()
            told.add(proc.pid)


def _learn_all(pending: list[RunJob], jobs: int, log) -> None:
    if jobs == 1 or len(pending) <= 1:
        for job in pending:
            log(f"[compare] {job.label}")
            learn_and_evaluate(job)
        return
    import multiprocessing
    import os
    from dataclasses import replace
    from multiprocessing.connection import wait

    from mixline.sim.cpu import default_threads
    from mixline.train.runlog import stop_on_signals

    threads = max(1, default_threads() // jobs)
    # spawn: a fresh interpreter per run (forking a process that holds torch's thread pools is unsafe).
    # One process per run, started and signalled from here: a SIGTERM or SIGINT to this process reaches
    # the runs in progress (each finishes its update and saves) and no further run starts. (A pool's
    # workers outlive a signalled parent and take the next queued run.)
    ctx = multiprocessing.get_context("spawn")
    queue, running, failed, told = list(pending), {}, [], set()
    log(f"[compare] {len(pending)} runs, {jobs} at a time, {threads} thread(s) each (pid {os.getpid()})")
    with stop_on_signals() as stop:
        try:
            while running or (queue and stop["signal"] is None):
                while queue and len(running) < jobs and stop["signal"] is None:
                    job = queue.pop(0)
                    proc = ctx.Process(target=_learn_in_worker, args=(replace(job, threads=threads),))
                    proc.start()
                    running[proc.sentinel] = (proc, job)
                    log(f"[compare] {job.label} (pid {proc.pid})")
                if stop["signal"] is not None:
                    _tell_to_stop(running, told)
                for sentinel in wait(list(running), timeout=1.0):
                    proc, job = running.pop(sentinel)
                    proc.join()
                    if proc.exitcode == 0:
                        rate = json.loads((Path(job.run_dir) / EVAL_FILE).read_text())["success_rate"]
                        log(f"[compare] {job.label}: success {rate:.3f}")
                    else:
                        failed.append(job.label)
        finally:  # also on a second SIGINT: the runs still stop and save first
            _tell_to_stop(running, told)
            for proc, _ in running.values():
                proc.join()
    if stop["signal"] is not None:
        raise ConfigError("compare: stopped by a signal; the runs in progress saved; run the same command "
                          "again to continue")
    if failed:
        raise ConfigError(f"compare: {len(failed)} run(s) failed ({'; '.join(failed)}); their errors are above")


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
