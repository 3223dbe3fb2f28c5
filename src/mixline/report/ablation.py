"""The PPO vs CQL+PPO ablation: runs per (task, algo, seed), learning curves with a 95% band over
seeds (one panel per task), a table of final returns and success with 95% intervals, and the
difference of every pair of arms with Welch's t-test."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from mixline.report.curves import read_history, save_figure, smooth

# two-sided 95% Student-t quantiles by degrees of freedom (few seeds: the normal 1.96 is too narrow)
T95 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306, 9: 2.262, 10: 2.228}
FINAL_FRACTION = 0.1  # "final" = mean over the last 10% of a run's iterations
EVAL_FILE = "eval.json"  # in a run folder: `mixline eval --json` of its final policy


RATE_KEYS = ("success", "subgoal", "grasped")  # history keys of rates in [0, 1]


def mean_ci(xs, rate: bool = False) -> tuple[float, float, float]:
    """(mean, low, high) of the 95% t-interval of the mean (low = high = mean for one value); a
    `rate`'s interval is clipped to [0, 1], the values a rate can take."""
    x = np.asarray(xs, dtype=float)
    m = float(x.mean())
    if len(x) < 2:
        return m, m, m
    half = T95.get(len(x) - 1, 1.96) * float(x.std(ddof=1)) / math.sqrt(len(x))
    lo, hi = m - half, m + half
    return (m, max(lo, 0.0), min(hi, 1.0)) if rate else (m, lo, hi)


def series(run_dir, key: str) -> tuple[np.ndarray, np.ndarray]:
    h = [r for r in read_history(run_dir) if key in r]
    return np.array([r["env_steps"] for r in h], float), np.array([r[key] for r in h], float)


def final_value(run_dir, key: str) -> float:
    """The mean over the last 10% of iterations of history key `key`; "eval/X": X of the run's
    eval.json (its final policy evaluated by `mixline ablation --eval-episodes`), NaN without one."""
    if key.startswith("eval/"):
        path = Path(run_dir) / EVAL_FILE
        return float(json.loads(path.read_text())[key[5:]]) if path.is_file() else float("nan")
    _, y = series(run_dir, key)
    if len(y) == 0:
        return float("nan")
    k = max(1, int(len(y) * FINAL_FRACTION))
    return float(y[-k:].mean())


def metrics_of(task: str, evaluated: bool = False) -> list[tuple[str, str]]:
    """[(history key, label)]: return for locomotion; for the coffee stages rolling task success,
    each arm's sub-goal rate (stage 1: its object lifted; what a short budget reaches first) and
    the shaped return. `evaluated`: also the final policy's evaluated success (coffee) or return."""
    coffee = task.startswith("coffee/")
    ev = [("eval/success_rate", "eval success") if coffee else ("eval/mean_return", "eval return")] if evaluated else []
    if not coffee:
        return [("rollout/return", "return"), *ev]
    arms = ([(f"rollout/subgoal_{a}", f"{a} sub-goal") for a in ("spoon_arm", "cup_arm")]
            if task == "coffee/grasp_lift" else [])
    return [("rollout/success_rolling", "success"), *arms, ("rollout/return", "return"), *ev]


HELDOUT = "eval/success"  # history key of the periodic held-out evaluation (run.eval_every)


def heldout_curve(run_dir) -> tuple[np.ndarray, np.ndarray]:
    """(env steps, held-out success) of a run's periodic held-out evaluations."""
    return series(run_dir, HELDOUT)


def first_reaching(run_dir, target: float) -> dict | None:
    """The first held-out evaluation at or above `target`: its iteration, env steps and the run's
    wall-clock then (s, evaluations and warm start included); None if none reached it."""
    for r in read_history(run_dir):
        if r.get(HELDOUT, -1.0) >= target:
            return {"iteration": r["iteration"], "env_steps": r["env_steps"], "wall_s": round(r["elapsed_s"], 1)}
    return None


def phase_history(run_dir) -> list[dict]:
    """Wait-training phases in the order they ran: name, first iteration and env steps, and the
    learning arms' phase success (`wait/phase_success`) at the phase's last iteration (what it
    advanced on: compare with its threshold and budget)."""
    out: list[dict] = []
    for r in read_history(run_dir):
        name = r.get("wait/phase_name")
        if name is None:
            continue
        if not out or out[-1]["phase"] != name:
            out.append({"phase": name, "iteration": r["iteration"], "env_steps": r["env_steps"]})
        out[-1]["success_at_end"] = r.get("wait/phase_success")
    return out


def trained_with(run_dir) -> dict:
    """How a run was trained, from its own files: each start's commit, dirty flag and command line
    (provenance.json: one entry per start, resumes included) and the settings an ablation varies."""
    run_dir = Path(run_dir)
    starts = json.loads((run_dir / "provenance.json").read_text()) if (run_dir / "provenance.json").is_file() else []
    starts = [starts] if isinstance(starts, dict) else starts
    cfg = json.loads((run_dir / "config.json").read_text()) if (run_dir / "config.json").is_file() else {}
    return {"starts": [{k: p.get(k) for k in ("started_utc", "git_commit", "git_dirty", "argv")} for p in starts],
            "max_minutes": cfg.get("run", {}).get("max_minutes"), "wait": cfg.get("wait"),
            "warm_start_episodes": cfg.get("warm_start", {}).get("episodes")}


def _evaluated(algos: dict) -> bool:
    """Eval rows for a task only where every run of it has its eval.json."""
    return all((Path(d) / EVAL_FILE).is_file() for dirs in algos.values() for d in dirs)


def plot(runs: dict, out) -> Path:
    """`runs`: {task: {algo: [run_dir per seed]}} -> one panel per task and metric, mean and 95%
    band per algo."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    panels = [(task, algos, key, label) for task, algos in runs.items() for key, label in metrics_of(task)]
    panels += [(task, algos, HELDOUT, "held-out success") for task, algos in runs.items()
               if all(len(heldout_curve(d)[0]) for dirs in algos.values() for d in dirs)]
    fig, axes = plt.subplots(1, len(panels), figsize=(5 * len(panels), 3.8), squeeze=False)
    for ax, (task, algos, key, label) in zip(axes[0], panels):
        for k, (algo, dirs) in enumerate(algos.items()):
            # each seed's curve smoothed over 20 iterations (rolling success is smooth already; the
            # held-out evaluations are few, and a run that stopped at its target keeps its last value)
            raw = key.endswith("rolling") or key == HELDOUT
            curves = [(x, y if raw else np.array(smooth(list(y)))) for x, y in (series(d, key) for d in dirs)]
            _band(ax, curves, f"C{k}", algo, rate=any(r in key for r in RATE_KEYS), hold_last=key == HELDOUT)
        smoothed = not (key.endswith("rolling") or key == HELDOUT)
        ax.set(title=task, xlabel="env steps", ylabel=label + (" (20-it. mean)" if smoothed else ""))
        ax.legend(fontsize=8)
    fig.tight_layout()
    return save_figure(fig, out)


def _band(ax, curves: list, color: str, name: str, rate: bool, hold_last: bool,
          each: bool = False) -> None:
    """The mean of per-seed (x, y) curves and its 95% t-band over seeds. `hold_last`: over the
    longest run's steps, a shorter run keeping its last value (a run that stopped on its target);
    otherwise over the shortest. A `rate`'s band stays within [0, 1]. `each`: also every seed's
    own curve, thin (with 2-3 seeds the t-band alone is too wide to read)."""
    curves = [c for c in curves if len(c[0])]
    if not curves:
        return
    grid = np.linspace(0, (max if hold_last else min)(c[0][-1] for c in curves), 100)
    ys = np.stack([np.interp(grid, x, y) for x, y in curves])
    m = ys.mean(0)
    ax.plot(grid, m, color=color, label=f"{name} ({len(curves)} seeds)")
    if each and len(curves) > 1:
        for x, y in curves:
            ax.plot(x, y, color=color, linewidth=0.7, alpha=0.5)
    if len(curves) > 1:
        half = T95.get(len(curves) - 1, 1.96) * ys.std(0, ddof=1) / math.sqrt(len(curves))
        lo, hi = m - half, m + half
        if rate:
            lo, hi = lo.clip(0.0, 1.0), hi.clip(0.0, 1.0)
        ax.fill_between(grid, lo, hi, color=color, alpha=0.2)


def plot_heldout_rows(rows: list[dict], out) -> Path:
    """From `runs_json` rows (e.g. merged from several ablation JSONs): one panel per task, held-out
    success against env steps, one line per arm with its 95% band over seeds and each seed's curve."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    tasks = list(dict.fromkeys(r["task"] for r in rows))
    fig, axes = plt.subplots(1, len(tasks), figsize=(5 * len(tasks), 3.8), squeeze=False)
    for ax, task in zip(axes[0], tasks):
        arms = list(dict.fromkeys(r["arm"] for r in rows if r["task"] == task))
        for k, arm in enumerate(arms):
            curves = [tuple(np.array(c, float).T) for r in rows
                      if r["task"] == task and r["arm"] == arm and (c := r.get("heldout_curve"))]
            _band(ax, curves, f"C{k}", arm, rate=True, hold_last=True, each=True)
        ax.set(title=task, xlabel="env steps", ylabel="held-out success")
        ax.legend(fontsize=8)
    fig.tight_layout()
    return save_figure(fig, out)


def _fmt(x: float) -> str:
    """Returns as whole numbers, rates and small values with 3 significant digits."""
    return f"{x:.0f}" if abs(x) >= 100 else f"{x:.3g}"


def welch(base, other) -> tuple[float, float, float]:
    """(t, degrees of freedom, two-sided p) of Welch's unequal-variance t-test of mean(other) −
    mean(base); seeds of different arms are independent runs. NaN where both arms have no spread."""
    from scipy import stats
    r = stats.ttest_ind(np.asarray(other, float), np.asarray(base, float), equal_var=False)
    return float(r.statistic), float(r.df), float(r.pvalue)


def table(runs: dict, wall: dict) -> str:
    lines = ["| task | algo | seeds | final (mean ± std over seeds, 95% CI) | per seed | env steps | "
             "wall-clock per run (min) |",
             "|---|---|---|---|---|---|---|"]
    # {(task, algo, history key): each seed's final value}, read once for both tables
    metrics = {task: metrics_of(task, _evaluated(algos)) for task, algos in runs.items()}
    finals_of = {(task, algo, key): [final_value(d, key) for d in dirs]
                 for task, algos in runs.items() for algo, dirs in algos.items() for key, _ in metrics[task]}
    # each run's last logged env-step count, read once per run
    steps_of = {d: (read_history(d) or [{"env_steps": 0}])[-1]["env_steps"]
                for algos in runs.values() for dirs in algos.values() for d in dirs}
    for task, algos in runs.items():
        for (key, label), (algo, dirs) in ((metric, a) for metric in metrics[task] for a in algos.items()):
            finals = finals_of[task, algo, key]
            m, lo, hi = mean_ci(finals, rate=any(r in key for r in RATE_KEYS))
            steps = [steps_of[d] for d in dirs]
            minutes = [wall.get(str(d), float("nan")) / 60 for d in dirs]
            sd = float(np.std(finals, ddof=1)) if len(finals) > 1 else 0.0
            lines.append(f"| {task} | {algo} | {len(dirs)} | "
                         f"{label} {_fmt(m)} ± {_fmt(sd)} ({_fmt(lo)} to {_fmt(hi)}) | "
                         f"{', '.join(_fmt(x) for x in finals)} | {int(np.mean(steps))} | "
                         f"{np.mean(minutes):.1f} |")
    return "\n".join(lines + _differences(runs, metrics, finals_of) + _constraint(runs))


def earlier_pairs(items: list) -> list[tuple]:
    """(earlier, later) for every pair of `items`, grouped by the later one: each arm is tested
    against every arm listed before it."""
    return [(items[i], items[j]) for j in range(len(items)) for i in range(j)]


def _differences(runs: dict, metrics: dict, finals_of: dict) -> list[str]:
    """Each arm against every earlier one of its task, per metric (both with >= 2 seeds)."""
    rows = []
    for task, algos in runs.items():
        for (base, base_dirs), (algo, dirs) in earlier_pairs(list(algos.items())):
            if len(base_dirs) < 2 or len(dirs) < 2:
                continue
            for key, label in metrics[task]:
                a, b = finals_of[task, base, key], finals_of[task, algo, key]
                t, df, p = welch(a, b)
                test = "no spread in either arm" if math.isnan(t) else f"t = {t:.2f}, {df:.1f} d.o.f., p = {p:.2g}"
                rows.append(f"| {task} | {label} | {algo} − {base} | {_fmt(float(np.mean(b) - np.mean(a)))} | {test} |")
    if not rows:
        return []
    return ["", "| task | metric | arms | difference of means | Welch's t-test |", "|---|---|---|---|---|", *rows]


def success_summary(rows: list[dict]) -> dict:
    """From `runs_json` rows: per task and arm the final evaluations' success (mean, 95% interval,
    per seed), the env steps the runs took to their stop, and how many runs reached 90% held-out
    success (their mean env steps and wall-clock then); Welch's test of every arm against every
    earlier one (both >= 2 evaluated seeds; t and p None where neither arm has spread) on the
    success (`metric` "success") and on the env steps to the stop ("env_steps": with a stop on the
    evaluation target, the cost of getting there)."""
    by: dict = {}
    for r in rows:
        if r["success"] is not None:
            by.setdefault(r["task"], {}).setdefault(r["arm"], []).append(r)
    summary, tests = {}, []
    for task, arms in by.items():
        summary[task] = {}
        for arm, rs in arms.items():
            xs = [r["success"] for r in rs]
            m, lo, hi = mean_ci(xs, rate=True)
            hits = [r["reached_90"] for r in rs if r.get("reached_90")]
            steps = [r.get("env_steps") for r in rs]
            reached = {"runs": len(hits), "of": len(xs),
                       "env_steps_mean": float(np.mean([h["env_steps"] for h in hits])) if hits else None,
                       "wall_s_mean": float(np.mean([h["wall_s"] for h in hits])) if hits else None}
            summary[task][arm] = {"mean": m, "ci95": [lo, hi], "per_seed": xs, "reached_90": reached,
                                  "env_steps_mean": float(np.mean(steps)) if None not in steps else None}
        for base, arm in earlier_pairs(list(arms)):
            for metric in ("success", "env_steps"):
                a, b = ([r.get(metric) for r in arms[k]] for k in (base, arm))
                if len(a) < 2 or len(b) < 2 or None in a + b:
                    continue
                t, df, p = welch(a, b)
                stat = {"t": None, "dof": None, "p": None} if math.isnan(t) else {"t": t, "dof": df, "p": p}
                tests.append({"task": task, "metric": metric, "arms": f"{arm} − {base}",
                              "difference": float(np.mean(b) - np.mean(a)), **stat})
    return {"summary": summary, "tests": tests}


def constraint_summary(run_dir) -> dict | None:
    """How a CQL+PPO run's conservative constraint behaved: the iteration means of the gap
    E_ρV − E_DV the penalty acts on, the fraction of PPO minibatch steps where it exceeded τ (the
    constraint bound), and the dual variable α′ (a few points of its course); None for other runs."""
    _, gap = series(run_dir, "cql/gap")  # logged once D holds states; α′ from the first iteration
    if len(gap) == 0:
        return None
    x, alpha = series(run_dir, "cql/alpha_prime")
    _, bound = series(run_dir, "cql/bound_fraction")  # older runs did not log it
    picks = sorted({round(i) for i in np.linspace(0, len(alpha) - 1, 11)})
    return {"gap_mean": float(gap.mean()), "gap_min": float(gap.min()), "gap_max": float(gap.max()),
            "bound_fraction": float(bound.mean()) if len(bound) else None,
            "alpha_prime_min": float(alpha.min()), "alpha_prime_max": float(alpha.max()),
            "alpha_prime_last": float(alpha[-1]),
            "alpha_prime_course": [[int(x[i]), float(alpha[i])] for i in picks]}


def _constraint(runs: dict) -> list[str]:
    """Per CQL+PPO run: `constraint_summary` as a table row."""
    rows = []
    for task, algos in runs.items():
        for algo, dirs in algos.items():
            for d in dirs:
                c = constraint_summary(d)
                if c is None:
                    continue
                bound = "n/a" if c["bound_fraction"] is None else f"{c['bound_fraction']:.0%}"
                rows.append(f"| {task} | {algo} | {Path(d).name} | {c['gap_mean']:.3g} | "
                            f"{c['gap_min']:.3g} to {c['gap_max']:.3g} | {bound} | "
                            f"{c['alpha_prime_min']:.2g} to {c['alpha_prime_max']:.2g}, "
                            f"{c['alpha_prime_last']:.2g} at the end |")
    if not rows:
        return []
    return ["", "| task | algo | run | mean gap E_ρV − E_DV | gap range | updates where it bound (gap > τ) | α′ |",
            "|---|---|---|---|---|---|---|", *rows]
