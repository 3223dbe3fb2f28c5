"""Offscreen RGB frames of one world of a `BatchedEnv` (any backend), via `mujoco.Renderer`.

GL backend: MuJoCo reads MUJOCO_GL once, inside `import mujoco`, and with MUJOCO_GL unset it picks
GLFW, which needs a display. Setting MUJOCO_GL=egl before that import is not safe as a default:
where libEGL is missing, `import mujoco` itself then dies (AttributeError from PyOpenGL, which
mujoco does not catch), taking every command down with it. So nothing here sets the variable;
when the user left it unset, the renderer switches mujoco's context class to EGL on first use,
where a failure only means `RenderUnavailable`. An explicit MUJOCO_GL (egl/osmesa/glfw) is obeyed.
"""
from __future__ import annotations

import os
import sys

import mujoco
import numpy as np


class RenderUnavailable(RuntimeError):
    """No offscreen GL context could be created (e.g. no EGL driver)."""


def _use_egl_if_unset() -> None:
    from mujoco.rendering.classic import gl_context

    # _MUJOCO_GL is the value mujoco saw at import; "" means unset (it fell back to GLFW).
    if sys.platform.startswith("linux") and getattr(gl_context, "_MUJOCO_GL", None) == "":
        from mujoco.egl import GLContext  # raises (not only ImportError) where EGL is missing

        gl_context.GLContext = GLContext  # mujoco.Renderer looks this up at construction


class Renderer:
    """Reusable offscreen renderer. The GL context is created on first use and re-created only
    when the model or the image size changes; call `close()` (or use as a context manager).
    GL contexts are bound to a thread: render from the thread that created it."""

    def __init__(self):
        self._r: mujoco.Renderer | None = None
        self._key = None

    def render(self, env, env_id: int = 0, camera: str = "front", width: int = 640,
               height: int = 480) -> np.ndarray:
        """RGB frame (height, width, 3) uint8 of world `env_id` of `env` seen from `camera`."""
        world = getattr(env.backend, "world_data", None)
        if world is None:
            raise RenderUnavailable(f"the {type(env.backend).__name__} backend cannot hand out a world to render")
        if not 0 <= env_id < env.backend.num_envs:
            raise IndexError(f"env_id {env_id} out of range [0, {env.backend.num_envs})")
        return self.render_data(env.backend.model, world(env_id), camera, width, height)

    def render_data(self, model: mujoco.MjModel, data: mujoco.MjData, camera: str = "front",
                    width: int = 640, height: int = 480) -> np.ndarray:
        if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera) < 0:
            names = [model.camera(i).name for i in range(model.ncam)]
            raise ValueError(f"unknown camera '{camera}' (known: {', '.join(names)})")
        gw, gh = model.vis.global_.offwidth, model.vis.global_.offheight
        if not (0 < width <= gw and 0 < height <= gh):
            raise ValueError(f"image size {width}x{height} must be positive and within the model's "
                             f"offscreen buffer {gw}x{gh}")
        r = self._renderer(model, width, height)
        r.update_scene(data, camera=camera)
        return r.render()

    def _renderer(self, model, width, height) -> mujoco.Renderer:
        key = (id(model), width, height)
        if self._r is None or self._key != key:
            self.close()
            try:
                _use_egl_if_unset()
                self._r = mujoco.Renderer(model, height=height, width=width)
            except Exception as err:  # ImportError, AttributeError, FatalError, GLError: backend-dependent
                raise RenderUnavailable(f"cannot create an offscreen GL context (MUJOCO_GL="
                                        f"{os.environ.get('MUJOCO_GL', 'unset: EGL')}): {err!r}") from err
            self._key = key
        return self._r

    def close(self) -> None:
        if self._r is not None:
            self._r.close()
            self._r = None
            self._key = None

    def __enter__(self) -> Renderer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
