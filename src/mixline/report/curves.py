"""Learning curves of training runs (history.jsonl) as PNG."""
from __future__ import annotations

import json
from pathlib import Path

SERIES = (("rollout/success_rolling", "task success (rolling)"), ("rollout/subgoal_spoon_arm", "spoon arm sub-goal"),
          ("rollout/subgoal_cup_arm", "cup arm sub-goal"),
          ("rollout/grasped_spoon_arm", "spoon arm grasp (wait phase)"),
          ("rollout/grasped_cup_arm", "cup arm grasp (wait phase)"))
LINES = ("-", "--", ":", "-.", (0, (1, 3)))  # one style per series


def read_history(run_dir) -> list[dict]:
    path = Path(run_dir) / "history.jsonl"
    if not path.is_file():
        raise FileNotFoundError(f"no training history at {path}")
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def smooth(xs: list[float], k: int = 20) -> list[float]:
    """Trailing moving average over the last `k` values (per-iteration rollout means are noisy)."""
    out, acc = [], []
    for x in xs:
        acc.append(x)
        if len(acc) > k:
            acc.pop(0)
        out.append(sum(acc) / len(acc))
    return out


X_AXES = {"minutes": ("wall-clock (min)", lambda r: r["elapsed_s"] / 60),
          "steps": ("env steps (millions)", lambda r: r["env_steps"] / 1e6)}


def plot_runs(runs: dict[str, str | Path], out, title: str = "", x: str = "minutes") -> Path:
    """One figure: success (and per-arm sub-goals) and return against wall-clock minutes or env
    steps (`x`), one colour per run, wait-phase changes marked."""
    if x not in X_AXES:
        raise ValueError(f"x axis must be one of {sorted(X_AXES)}, got {x!r}")
    x_label, x_of = X_AXES[x]
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_s, ax_r) = plt.subplots(1, 2, figsize=(12, 4.2))
    for k, (label, run_dir) in enumerate(runs.items()):
        h = read_history(run_dir)
        colour = f"C{k}"
        t = [x_of(r) for r in h]
        for j, (key, name) in enumerate(SERIES):
            ys = [r.get(key) for r in h]
            pts = [(x, y) for x, y in zip(t, ys) if y is not None]
            if not pts:
                continue
            xs, vals = zip(*pts)
            vals = vals if key.endswith("rolling") else smooth(list(vals))
            ax_s.plot(xs, vals, color=colour, ls=LINES[j], lw=1.5 if j == 0 else 1.0,
                      label=f"{label}: {name}")
        rets = [(x, r["rollout/return"]) for x, r in zip(t, h) if "rollout/return" in r]
        if rets:
            xs, vals = zip(*rets)
            ax_r.plot(xs, smooth(list(vals)), color=colour, label=label)
        for a, b, x in zip(h, h[1:], t[1:]):
            if a["wait/phase"] != b["wait/phase"]:
                for ax in (ax_s, ax_r):
                    ax.axvline(x, color=colour, alpha=0.3, lw=0.8)
                ax_s.text(x, 1.02, b["wait/phase_name"], color=colour, fontsize=7, rotation=90, va="bottom")
    ax_s.set(xlabel=x_label, ylabel="rate", ylim=(0, 1.1), title="success (training rollouts)")
    ax_r.set(xlabel=x_label, ylabel="episode return", title="return (smoothed)")
    for ax, loc in ((ax_s, "lower right"), (ax_r, "best")):
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7, loc=loc)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return save_figure(fig, out, dpi=110)


def save_figure(fig, out, dpi: int = 100) -> Path:
    """Write a matplotlib figure atomically (format from the suffix) and close it."""
    import matplotlib.pyplot as plt

    from mixline.data.atomic import atomic_path
    out = Path(out)
    with atomic_path(out) as tmp:
        fig.savefig(tmp, dpi=dpi, format=out.suffix.lstrip(".") or "png")
    plt.close(fig)
    return out
