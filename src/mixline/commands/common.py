"""Pieces shared by the episode-running commands (expert, eval): the human-readable result table
and the --video/--episodes checks."""
from __future__ import annotations

from mixline.workflows.evaluate import check_episode_spec


def check_episode_args(args) -> None:
    check_episode_spec(args.episodes, args.num_envs, getattr(args, "video", None))


def result_table(r: dict) -> str:
    lo, hi = r["success_ci95"]
    lines = [(f"task {r['task']}: {r['successes']}/{r['episodes']} successful = {100 * r['success_rate']:.1f}% "
              f"(95% CI {100 * lo:.1f}-{100 * hi:.1f}%), seed {r['seed']}"),
             f"mean episode length {r['mean_episode_length']:.1f} steps (limit {r['episode_length']})",
             "stage success: " + ", ".join(f"{k} {100 * v:.1f}%" for k, v in r["stage_success"].items()),
             "failures: " + (", ".join(f"{k} {v}" for k, v in r["failures"].items()) or "none"),
             *([f"mean return {r['mean_return']:.2f}"] if "mean_return" in r else []),
             (f"largest contact forces: arm-arm {r['max_arm_arm_force_n']:.2f} N, "
              f"spoon-cup {r['max_spoon_cup_force_n']:.2f} N"),
             (f"wall clock {r['wall_clock_s']:.1f} s ({r['batch_steps']} batch steps of {r['num_envs']} envs), "
              f"{r['total_wall_clock_s']:.1f} s in all")]
    if "start_bank" in r:
        b = r["start_bank"]["stages"]
        lines.append("start bank: " + ", ".join(f"{k} {v['successes']}/{v['episodes']}" for k, v in b.items()))
    return "\n".join(lines)
