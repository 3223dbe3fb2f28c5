"""`BatchedEnv`: the torch env API over a task and a backend, with auto-reset.

step(actions) -> (obs, reward, terminated, truncated, info), all leading size num_envs. Envs that
finish are reset inside the same call; their last observation is in info["final_obs"] (rows where
info["done"] is set), so value bootstrapping at time-outs sees the true final state.

Physics faults: a world whose observation or reward is not finite after a step, whose clock went
back (MuJoCo resets a diverging world itself, with a warning), or that the task flags as
"failure/physics_fault" is terminated and reset
in the same call, its reward, terms and final observation are zeroed (NaN never leaves the env),
and it is counted: info["physics_fault"] (N,) bool and `physics_faults` (a running total). The
other worlds are untouched.
"""
from __future__ import annotations

import numpy as np
import torch

from mixline.tasks.base import Task


class BatchedEnv:
    def __init__(self, task: Task, backend, seed: int = 0, name: str = ""):
        self.task = task
        self.backend = backend
        self.name = name
        self.num_envs = backend.num_envs
        self.obs_dim = task.obs_dim
        self.action_dim = task.action_dim
        self.device = backend.device
        self.episode_length = task.episode_length
        self.generator = torch.Generator(device=self.device)
        self.seed(seed)
        n = self.num_envs
        self.episode_step = torch.zeros(n, dtype=torch.long, device=self.device)
        self.episode_return = torch.zeros(n, dtype=torch.float32, device=self.device)
        self._obs = None
        self._clock = backend.time.clone()  # each world's simulation time after the last step or reset
        self._half_step = 0.5 * backend.model.opt.timestep * backend.substeps
        self.physics_faults = 0  # worlds found faulty and reset since construction (checkpointed)
        self.last_info: dict | None = None  # info of the last step (actors that need sub-goal flags)

    # -- public API -------------------------------------------------------------------------
    @property
    def mj_model(self):
        return self.backend.model

    def seed(self, seed: int) -> None:
        self.generator.manual_seed(int(seed))

    @torch.no_grad()
    def reset(self, seed: int | None = None) -> torch.Tensor:
        if seed is not None:
            self.seed(seed)
        all_ids = torch.arange(self.num_envs, device=self.device)
        self.task.reset(all_ids, self.generator)
        self.episode_step.zero_()
        self.episode_return.zero_()
        self._obs = self.task.observe()
        self._clock = self.backend.time.clone()
        self.last_info = None
        return self._obs.clone()

    @torch.no_grad()  # nothing here is differentiated; skipping autograd bookkeeping is cheaper
    def step(self, actions: torch.Tensor, truncate: torch.Tensor | None = None):
        """`truncate` (N,) bool: episodes the caller ends after this step (time-out semantics, e.g.
        wait training's `end_on_goal`)."""
        if self._obs is None:
            raise RuntimeError("call reset() before step()")
        actions = self._check_actions(actions)
        self.task.apply_actions(actions)
        self.backend.step()
        res = self.task.evaluate()
        obs = self.task.observe()  # after evaluate: an observation may carry the progress it just updated
        fault = self._faults(obs, res)
        self.episode_step += 1
        self.episode_return += res.reward
        terminated = res.terminated
        truncated = self.episode_step >= self.episode_length
        if res.truncated is not None:
            truncated = truncated | res.truncated
        if truncate is not None:
            truncated = truncated | truncate.to(truncated.device)
        truncated = truncated & ~terminated
        done = terminated | truncated
        info = {"reward_terms": res.terms, "success": res.success, "done": done, **res.extras,
                "physics_fault": fault}
        if bool(done.any()):
            ids = torch.nonzero(done).squeeze(1)
            info["final_obs"] = obs.clone()
            info["episode"] = {"return": self.episode_return[ids].clone(),
                               "length": self.episode_step[ids].clone(), "env_ids": ids,
                               "success": res.success[ids].clone()}
            self.task.reset(ids, self.generator)
            self.episode_step[ids] = 0
            self.episode_return[ids] = 0
            obs[ids] = self.task.observe()[ids]
        self._clock = self.backend.time.clone()
        self._obs = obs
        self.last_info = info
        return obs.clone(), res.reward, terminated, truncated, info

    def _faults(self, obs: torch.Tensor, res) -> torch.Tensor:
        """(N,) worlds that faulted this step; sanitizes `obs` and `res` in place for them."""
        fault = ~torch.isfinite(obs.sum(1) + res.reward)  # one reduction: NaN/inf survive sums
        fault |= self.backend.time < self._clock + self._half_step  # MuJoCo reset it mid-step
        flagged = res.extras.get("failure/physics_fault")
        if flagged is not None:
            fault |= flagged
        if bool(fault.any()):  # rare path
            keep = ~fault
            obs.copy_(torch.where(keep[:, None], obs, 0.0))
            res.reward = torch.where(keep, res.reward, 0.0)
            res.terms = {k: torch.where(keep, v, 0.0) for k, v in res.terms.items()}
            for k, v in res.extras.items():
                if v.is_floating_point():  # e.g. per-arm reward shares
                    res.extras[k] = torch.where(keep.view(-1, *[1] * (v.dim() - 1)), v, 0.0)
            res.terminated = res.terminated | fault
            res.success = res.success & keep
            if flagged is not None:
                flagged |= fault
            self.physics_faults += int(fault.sum())
        return fault

    @property
    def last_obs(self) -> torch.Tensor:
        """The observation the next action responds to (after any auto-reset)."""
        if self._obs is None:
            raise RuntimeError("call reset() before reading last_obs")
        return self._obs

    def state_dict(self) -> dict:
        """Everything needed to continue this env exactly (training checkpoints): physics of all
        worlds, task bookkeeping, episode counters, the reset RNG and the last observation."""
        return {"backend": self.backend.snapshot(), "task": self.task.state_dict(),
                "episode_step": self.episode_step.clone(), "episode_return": self.episode_return.clone(),
                "generator": self.generator.get_state(), "obs": None if self._obs is None else self._obs.clone(),
                "physics_faults": self.physics_faults}

    def load_state_dict(self, d: dict) -> None:
        self.backend.restore(d["backend"])
        self.task.load_state_dict(d["task"])
        self.episode_step.copy_(d["episode_step"])
        self.episode_return.copy_(d["episode_return"])
        self.generator.set_state(d["generator"])
        self.physics_faults = int(d.get("physics_faults", 0))
        self._clock = self.backend.time.clone()
        self._obs = None if d["obs"] is None else d["obs"].clone().to(self.device)

    def get_physics_state(self, env_ids) -> np.ndarray:
        """Full physics state (mujoco mjSTATE_FULLPHYSICS layout) of the chosen envs, (len, nstate)."""
        return self.backend.get_state(env_ids)

    def set_physics_state(self, env_ids, states: np.ndarray) -> None:
        self.backend.set_state(env_ids, states)
        self._clock = self.backend.time.clone()
        self.task.after_reset(torch.as_tensor(np.asarray(env_ids), device=self.device).reshape(-1))
        self._obs = self.task.observe()

    def render(self, env_id: int = 0, camera: str = "front", width: int = 640, height: int = 480):
        """RGB frame (height, width, 3) uint8 of one env, rendered offscreen (EGL by default)."""
        if getattr(self, "_renderer", None) is None:
            from mixline.sim.render import Renderer
            self._renderer = Renderer()
        return self._renderer.render(self, env_id, camera, width, height)

    def close(self) -> None:
        if getattr(self, "_renderer", None) is not None:
            self._renderer.close()
            self._renderer = None
        self.backend.close()

    # -- validation -------------------------------------------------------------------------
    def _check_actions(self, actions) -> torch.Tensor:
        if not isinstance(actions, torch.Tensor):
            raise TypeError(f"actions must be a torch.Tensor of shape ({self.num_envs}, {self.action_dim}), "
                            f"got {type(actions).__name__}")
        if actions.shape != (self.num_envs, self.action_dim):
            raise ValueError(f"actions must have shape ({self.num_envs}, {self.action_dim}), "
                             f"got {tuple(actions.shape)}")
        if not actions.is_floating_point():
            raise TypeError(f"actions must be floating point, got {actions.dtype}")
        if actions.device != self.device:
            raise ValueError(f"actions are on {actions.device}, the env runs on {self.device}")
        if not bool(torch.isfinite(actions).all()):
            bad = torch.nonzero(~torch.isfinite(actions).all(dim=1)).squeeze(1)[:8].tolist()
            raise ValueError(f"actions contain NaN or inf (env rows {bad})")
        return actions.clamp(-1.0, 1.0)
