"""The report of a `mixline run`: report.md with the success table of the four whole-task
approaches, learning curves per stage, CQL losses and α′, and the video."""
from __future__ import annotations

import json
from pathlib import Path

from mixline.data.atomic import atomic_write_text
from mixline.report.curves import plot_runs, read_history, save_figure
from mixline.workflows.offline import IMITATION

ALGO_NAMES = {"cql": "CQL", "cql_bc": "CQL+BC (CQL with a BC term)",
              "cql_awr": "CQL-AWR (CQL critics, advantage-weighted actor)", "iql": "IQL", "bc": "BC",
              "filtered_bc": "filtered BC (BC on the successful episodes)"}
OFFLINE_SERIES = (("loss/bellman", "Bellman loss"), ("cql/gap", "CQL gap"), ("cql/alpha_prime", "α′"),
                  ("loss/actor", "actor loss"))


def plot_offline(run_dir, out) -> Path:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    h = read_history(run_dir)
    fig, axes = plt.subplots(1, len(OFFLINE_SERIES), figsize=(14, 3.2))
    for ax, (key, name) in zip(axes, OFFLINE_SERIES):
        pts = [(r["update"], r[key]) for r in h if key in r]
        if pts:
            ax.plot(*zip(*pts), lw=1.2)
        ax.set(title=name, xlabel="update")
    fig.tight_layout()
    return save_figure(fig, out)


def _row(name: str, what: str, r: dict | None) -> str:
    if not r:
        return f"| {name} | {what} | not run | | | |"
    lo, hi = r["success_ci95"]
    stages = ", ".join(f"{k} {100 * v:.1f}%" for k, v in r["stage_success"].items())
    return (f"| {name} | {what} | {r['successes']}/{r['episodes']} = {100 * r['success_rate']:.1f}% "
            f"({100 * lo:.1f}–{100 * hi:.1f}%) | {stages} | {r['mean_episode_length']:.0f} | {r['mean_return']:.1f} |")


def write_report(pipe) -> Path:
    out, res, r = pipe.out, pipe.results, pipe.r
    stage_dirs = {s: out / "train" / s for s in ("grasp_lift", "insert", "stir")}
    plots = {}
    for s, d in stage_dirs.items():
        if (d / "history.jsonl").is_file():
            plots[s] = plot_runs({s: d}, out / f"curves_{s}.png", title=f"coffee/{s} (PPO, {r.train_preset})")
    if (out / "train" / "full_ppo" / "history.jsonl").is_file():
        plots["full_ppo"] = plot_runs({"PPO on coffee/full": out / "train" / "full_ppo"}, out / "curves_full_ppo.png")
    for algo in ("cql", "cql_bc", "cql_awr"):
        if (out / "offline" / algo / "history.jsonl").is_file():
            plots[algo] = plot_offline(out / "offline" / algo, out / f"{algo}_losses.png")
    lines = [f"# Mixline run: {out}", "",
             f"Recipe: {json.dumps({k: v for k, v in vars(r).items()}, default=str)}", "",
             "## Stages (PPO)", "",
             "| stage | PPO starts from | iterations | env steps | wall-clock (s) | stop | start bank |",
             "|---|---|---|---|---|---|---|"]
    for k, s in enumerate(stage_dirs):
        t = res.get(f"{k + 1}_train_{s}", {})
        bank = res.get(f"{k}_bank_for_{s}", {}) if k else {}
        src = (f"{bank.get('source')} ({bank.get('policy_rows')} rows from the policy)" if bank else
               f"given: `{t['given']}`" if t.get("given") else "home pose" if not k else "")
        lines.append(f"| {s} | {_start(t)} | {t.get('iterations')} | {t.get('env_steps')} | "
                     f"{t.get('wall_clock_s')} | {t.get('stop')} | {src} |")
    fallbacks = [b for k, b in res.items() if "_bank_for_" in k and b.get("source") != "policy"]
    if fallbacks:
        lines += ["", f"**{len(fallbacks)} start bank(s) came from the scripted expert** because the previous "
                  "stage's policy gave too few success states: the later stages were trained, but the chain "
                  "(c) and the dataset do not come from working stage policies."]
    c = res.get("4_collect", {})
    lines += ["", "## Dataset", "", f"{c.get('episodes')} episodes, {c.get('transitions')} transitions from "
              f"`{r.collect_source}`; success {100 * c.get('success_rate', 0):.1f}%, stage reached "
              f"{c.get('stage_reached_counts')}; `{c.get('dataset')}`", "",
              f"## Whole task (coffee/full, {r.eval_episodes} episodes, seed {r.seeds()['eval']})", "",
              "| | policy | success (95% CI) | stage success | mean length | mean return |",
              "|---|---|---|---|---|---|",
              *[_row(f"(a{k + 1})", f"{ALGO_NAMES.get(a, a)} on the collected dataset", res.get(f"7_eval_{a}"))
                for k, a in enumerate(x for x in r.offline_algos if x not in IMITATION)],
              _row("(b)", "BC on the same data", res.get("7_eval_bc")),
              *([_row("(b2)", "filtered BC (BC on the successful episodes)", res.get("7_eval_filtered_bc"))]
                if "filtered_bc" in r.offline_algos else []),
              _row("(c)", "stage policies chained, oracle switching", res.get("7_eval_chain")),
              _row("(d)", f"PPO on coffee/full from scratch ({res.get('6_train_ppo_full', {}).get('env_steps')} env "
                   f"steps; budget {res.get('6_train_ppo_full', {}).get('env_step_budget')})",
                   res.get("7_eval_ppo_full")),
              "", "## Plots", ""]
    lines += [f"![{k}]({Path(p).name})" for k, p in plots.items()]
    v = res.get("8_video", {})
    lines += ["", f"Video of the offline policy: `{Path(v['video']).name}`" if v.get("video") else
              f"Video: not rendered ({v.get('error', 'disabled')})"]
    path = out / "report.md"
    atomic_write_text(path, "\n".join(lines) + "\n")
    return path


def _success(r: dict | None) -> dict | None:
    if not r:
        return None
    return {"success": r["success_rate"], "success_ci95": r["success_ci95"], "episodes": r["episodes"],
            "seed": r.get("seed")}


def _start(train: dict) -> str:
    """What a stage's PPO started from: a BC warm start (with the clone's own held-out figure), a
    given policy, or a random policy."""
    w = train.get("warm_start")
    if w:
        held = w.get("heldout_success")
        return (f"clone of the scripted expert ({w['episodes']} episodes, noise {w['noise']}"
                + (f"; clone alone {held:.3f} held-out" if held is not None else "") + ")")
    return "given" if train.get("given") else "random policy"


def step_seconds(step: dict) -> float:
    """Wall-clock of one recipe step. A training step resumed after an interruption timed only its
    last session (step_wall_s), while its runs' own clocks (wall_clock_s, kept in their checkpoints)
    cover every session: the larger of the two counts, over all attempts of a retried stage."""
    runs = step.get("attempts") or [step]
    trained = sum(float(a.get("wall_clock_s") or 0.0) for a in runs) if "stop" in step else 0.0
    return max(float(step.get("step_wall_s", 0.0)), trained)


def write_report_json(pipe) -> Path:
    """report.json beside report.md: the run's figures, seeds, overrides and provenance."""
    import dataclasses

    from mixline.train.provenance import current
    res, r = pipe.results, pipe.r
    stages = {}
    for k, s in enumerate(("grasp_lift", "insert", "stir")):
        t = res.get(f"{k + 1}_train_{s}", {})
        stages[s] = {"seed": r.seeds()["train"], "given": t.get("given"), "iterations": t.get("iterations"),
                     "env_steps": t.get("env_steps"), "wall_s": t.get("wall_clock_s"), "stop": t.get("stop"),
                     "heldout_best": t.get("heldout_best"), "selected_iteration": t.get("selected_iteration"),
                     "final": _success(res.get(f"{k + 1}_eval_{s}")), "retries": t.get("retries", 0),
                     "attempts": t.get("attempts", []), "warm_start": t.get("warm_start")}
    c = res.get("4_collect", {})
    offline = {}
    for algo in r.offline_algos:
        o = res.get(f"5_offline_{algo}", {})
        offline[algo] = {"algorithm": ALGO_NAMES.get(algo, algo), "updates": o.get("updates"),
                         "wall_s": o.get("wall_clock_s"), **(_success(res.get(f"7_eval_{algo}")) or {})}
    out = {"preset": pipe.preset, "overrides": list(pipe.overrides), "recipe": dataclasses.asdict(r),
           "seeds": r.seeds(), "stages": stages,
           "collection": {"episodes": c.get("episodes"), "transitions": c.get("transitions"),
                          "success": c.get("success_rate")},
           "offline": offline, "chain": _success(res.get("7_eval_chain")),
           "baseline_ppo_full": _success(res.get("7_eval_ppo_full")),
           "wall_s_total": round(sum(step_seconds(v) for v in res.values()), 1),
           "step_commits": {k: v.get("step_commit") for k, v in sorted(res.items())},
           "provenance": current()}
    path = pipe.out / "report.json"
    atomic_write_text(path, json.dumps(out, indent=1, default=str) + "\n")
    return path
