"""Gymnasium adapters over `BatchedEnv`: `MixlineEnv` (one env) and `MixlineVectorEnv` (N envs).

Both speak numpy and keep the batched env's same-step auto-reset semantics. Importing this module
registers the ids in `GYM_IDS` (gymnasium 1.x has no plugin entry points, so an import is needed):

    import gymnasium as gym
    import mixline.envs.gym  # noqa: F401  (registers mixline/Coffee*-v0)
    env = gym.make("mixline/CoffeeGraspLift-v0", episode_length=100)
    envs = gym.make_vec("mixline/CoffeeGraspLift-v0", num_envs=8, vectorization_mode="vector_entry_point")

`gym.make("mixline.envs.gym:mixline/CoffeeGraspLift-v0")` does the import itself. Extra keyword
arguments are config overrides passed to `make_env` (see `mixline.tasks.coffee.CoffeeConfig`).
`render_mode="rgb_array"` renders the "front" camera at 640x480 via `mixline.sim.render` (offscreen
EGL). Because the batched env resets inside the step that ends an episode, a frame rendered after
that step shows the next episode's start, not the last state.
"""
from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from mixline.envs.batched import BatchedEnv
from mixline.envs.registry import make_env

GYM_IDS = {
    "mixline/CoffeeGraspLift-v0": "coffee/grasp_lift",
    "mixline/CoffeeInsert-v0": "coffee/insert",
    "mixline/CoffeeStir-v0": "coffee/stir",
    "mixline/CoffeeFull-v0": "coffee/full",
}


RENDER_MODES = ["rgb_array"]


# -- shared helpers --------------------------------------------------------------------------
def _make_renderer(render_mode: str | None):
    """A frame renderer for `render_mode`, or None when not rendering."""
    if render_mode is None:
        return None
    if render_mode not in RENDER_MODES:
        raise ValueError(f"render_mode {render_mode!r} is not supported (supported: {RENDER_MODES})")
    # Imported only when rendering: the module sets up MuJoCo's GL backend (MUJOCO_GL) on import.
    from mixline.sim.render import Renderer
    return Renderer()


def _metadata(cls_metadata: dict, env: BatchedEnv) -> dict:
    """Per-instance metadata: frames come once per control step, and control_dt is overridable."""
    return {**cls_metadata, "render_fps": 1.0 / env.task.cfg.control_dt}


def _single_spaces(env: BatchedEnv) -> tuple[spaces.Box, spaces.Box]:
    """(observation, action) spaces of one env; observations are clipped by the task to ±obs_clip."""
    clip = float(env.task.cfg.obs_clip)
    obs = spaces.Box(-clip, clip, (env.obs_dim,), dtype=np.float32)
    act = spaces.Box(-1.0, 1.0, (env.action_dim,), dtype=np.float32)
    return obs, act


def _to_tensor(actions, shape: tuple[int, ...], env: BatchedEnv) -> torch.Tensor:
    """Numpy-like actions of `shape` -> a (num_envs, action_dim) float32 tensor on the env's device.

    The shape is checked here so the error names the adapter's shape, not the batched one."""
    a = np.asarray(actions, dtype=np.float32)
    if a.shape != shape:
        raise ValueError(f"actions must have shape {shape}, got {a.shape}")
    return torch.as_tensor(a, device=env.device).reshape(env.num_envs, env.action_dim)


def _to_numpy(tree, row: int | None = None):
    """Tensors (possibly in nested dicts) -> numpy copies, so callers never alias env buffers.

    With `row`, each tensor's row instead, as a python scalar where it is one."""
    if isinstance(tree, dict):
        return {k: _to_numpy(v, row) for k, v in tree.items()}
    if not isinstance(tree, torch.Tensor):
        return tree
    if row is not None:
        tree = tree[row]
        if tree.ndim == 0:
            return tree.item()
    return tree.detach().cpu().numpy().copy()


def _step_info(info: dict, row: int | None = None) -> dict[str, Any]:
    """The per-env part of a batched step info (reward terms, success, task extras), as numpy.

    Dropped: "done" (= terminated | truncated), "final_obs" (each adapter returns it its own way)
    and "episode" (its rows are packed by done env, and gymnasium's RecordEpisodeStatistics
    refuses to run when the key already exists)."""
    return _to_numpy({k: v for k, v in info.items() if k not in ("done", "final_obs", "episode")}, row)


# -- single env ------------------------------------------------------------------------------
class MixlineEnv(gym.Env):
    """One env of a task, as a `gymnasium.Env` (a `BatchedEnv` with num_envs=1 underneath).

    When an episode ends the observation returned is the episode's true last one (the batched env
    has already reset underneath), and `reset()` must be called before stepping again.
    """

    metadata = {"render_modes": RENDER_MODES}

    def __init__(self, task: str = "coffee/grasp_lift", seed: int = 0, render_mode: str | None = None,
                 device: str = "cpu", **overrides):
        self._renderer = _make_renderer(render_mode)
        self.render_mode = render_mode
        self.task_name = task
        self.batched = make_env(task, num_envs=1, seed=seed, device=device, **overrides)
        self.metadata = _metadata(self.metadata, self.batched)
        self.observation_space, self.action_space = _single_spaces(self.batched)
        self._needs_reset = True

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)  # seeds self.np_random, which gymnasium's checks expect
        obs = self.batched.reset(seed=seed)
        self._needs_reset = False
        return _to_numpy(obs[0]), {}

    def step(self, action):
        if self._needs_reset:
            raise gym.error.ResetNeeded("the episode has ended (or never started): call reset() before step()")
        obs, reward, terminated, truncated, info = self.batched.step(
            _to_tensor(action, self.action_space.shape, self.batched))
        terminated, truncated = bool(terminated[0]), bool(truncated[0])
        if terminated or truncated:
            # `obs` already holds the next episode's first observation; hand back the true last one.
            obs = info["final_obs"]
            self._needs_reset = True
        return _to_numpy(obs[0]), float(reward[0]), terminated, truncated, _step_info(info, row=0)

    def render(self):
        return None if self._renderer is None else self._renderer.render(self.batched, 0)

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
        self.batched.close()


# -- vector env ------------------------------------------------------------------------------
class MixlineVectorEnv(VectorEnv):
    """N envs of a task, as a `gymnasium.vector.VectorEnv` with same-step auto-reset.

    Envs that end are reset inside `step`: the returned observation row is the new episode's
    first, and, following gymnasium's SAME_STEP convention (as `SyncVectorEnv` builds it), info
    holds "final_obs" (object array, the last observation where "_final_obs" is set, else None)
    and "final_info" (the ending step's info, valid where "_final_info" is set). The top-level
    info carries "reward_terms" and "success" (and any task extras) for every env.
    """

    metadata = {"render_modes": RENDER_MODES, "autoreset_mode": AutoresetMode.SAME_STEP}

    def __init__(self, task: str = "coffee/grasp_lift", num_envs: int = 1, seed: int = 0, device: str = "cpu",
                 render_mode: str | None = None, **overrides):
        self._renderer = _make_renderer(render_mode)
        self.render_mode = render_mode
        self.task_name = task
        self.batched = make_env(task, num_envs=num_envs, seed=seed, device=device, **overrides)
        self.metadata = _metadata(self.metadata, self.batched)
        self.num_envs = self.batched.num_envs
        self.single_observation_space, self.single_action_space = _single_spaces(self.batched)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        return _to_numpy(self.batched.reset(seed=seed)), {}

    def step(self, actions):
        obs, reward, terminated, truncated, info = self.batched.step(
            _to_tensor(actions, self.action_space.shape, self.batched))
        infos = _step_info(info)
        done = _to_numpy(info["done"])
        if done.any():
            final_obs = np.full(self.num_envs, None, dtype=object)
            for i in np.flatnonzero(done):
                final_obs[i] = _to_numpy(info["final_obs"][i])
            infos.update(final_obs=final_obs, _final_obs=done.copy(), final_info=_step_info(info),
                         _final_info=done.copy())
        return _to_numpy(obs), _to_numpy(reward), _to_numpy(terminated), _to_numpy(truncated), infos

    def render(self):
        """One frame per env, as gymnasium's vector envs return them."""
        if self._renderer is None:
            return None
        return tuple(self._renderer.render(self.batched, i) for i in range(self.num_envs))

    def close_extras(self, **kwargs):
        if self._renderer is not None:
            self._renderer.close()
        self.batched.close()


# -- registration ----------------------------------------------------------------------------
def register_gym_envs() -> None:
    """Register `GYM_IDS` with gymnasium; ids already registered are left alone (no override warning)."""
    for env_id, task in GYM_IDS.items():
        if env_id not in gym.registry:
            gym.register(env_id, entry_point=f"{__name__}:MixlineEnv",
                         vector_entry_point=f"{__name__}:MixlineVectorEnv", kwargs={"task": task})


register_gym_envs()
