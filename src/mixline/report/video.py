"""Video of env 0's first episode, rendered offscreen while episodes run."""
from __future__ import annotations

from pathlib import Path

from mixline.config import ConfigError

FRAME_SKIP = 2  # every 2nd control step (30 fps)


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
