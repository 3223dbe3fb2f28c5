"""Pieces shared by the episode-running commands (expert, eval): video of env 0's first
episode, the human-readable result table, and the --video/--episodes checks."""
from __future__ import annotations

from pathlib import Path

from mixline.config import ConfigError

FRAME_SKIP = 2  # video: every 2nd control step (30 fps)


def check_episode_args(args) -> None:
    if args.episodes <= 0:
        raise ConfigError(f"--episodes must be positive, got {args.episodes}")
    if args.num_envs <= 0:
        raise ConfigError(f"--num-envs must be positive, got {args.num_envs}")
    video = getattr(args, "video", None)
    if video and Path(video).suffix.lower() not in (".mp4", ".gif"):
        raise ConfigError(f"--video must end in .mp4 or .gif, got '{Path(video).name}'")


def video_recorder(path, env):
    """A writer for env 0's first episode and the per-step callback that feeds it."""
    import imageio.v2 as imageio

    from mixline.sim.render import Renderer, RenderUnavailable

    renderer = Renderer()
    try:
        renderer.render(env, 0, "front", 640, 480)  # fail before creating any file
    except (RenderUnavailable, ValueError) as err:
        renderer.close()
        raise ConfigError(str(err)) from err
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fps = 1.0 / (env.task.cfg.control_dt * FRAME_SKIP)
    if out.suffix.lower() == ".gif":
        w = imageio.get_writer(out, duration=1000.0 / fps, loop=0)
    else:
        w = imageio.get_writer(out, fps=fps, codec="libx264", quality=8, macro_block_size=2)
    state = {"open": True}

    def on_step(step: int) -> None:
        if not state["open"]:
            return
        if step > 0 and int(env.episode_step[0]) == 0:  # env 0's first episode ended (and it was reset)
            state["open"] = False
            return
        if step % FRAME_SKIP == 0:
            w.append_data(renderer.render(env, 0, "front", 640, 480))

    class _Writer:
        def close(self):
            w.close()
            renderer.close()

    return _Writer(), on_step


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
