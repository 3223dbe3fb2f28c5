"""The contract between a batched task and `BatchedEnv`.

A task turns backend buffers into observations, rewards and terminations and owns its resets and
action mapping. All methods work on whole batches of torch tensors; nothing loops over envs.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import torch


@dataclass
class StepResult:
    reward: torch.Tensor  # (N,) float32, weighted sum of the terms
    terminated: torch.Tensor  # (N,) bool: failure or success end, not a time-out
    success: torch.Tensor  # (N,) bool
    terms: dict[str, torch.Tensor] = field(default_factory=dict)  # weighted per-term rewards (N,)
    truncated: torch.Tensor | None = None  # (N,) bool: the task ends these episodes without failure
    extras: dict[str, torch.Tensor] = field(default_factory=dict)


class Task:
    """Subclasses set `obs_dim`, `action_dim`, `episode_length`, `backend` and implement the rest."""

    obs_dim: int
    action_dim: int
    episode_length: int

    # Action columns per arm (wait training locks and masks them) and the columns the env overrides.
    action_groups: dict[str, list[int]] = {}

    def passive_actions(self) -> torch.Tensor | None:
        """(action_dim,) bool: dims the task overwrites (the policy's values there have no effect)."""
        return None

    def success_reward(self) -> float:
        """Per-step reward of the state after success, were the episode to go on (offline learners
        treat success as an absorbing state paying this; 0: nothing more to earn)."""
        return 0.0

    # Attributes holding per-env bookkeeping: saved and restored by state_dict (checkpoints).
    state_attrs: tuple[str, ...] = ()

    def state_dict(self) -> dict:
        out = {}
        for name in self.state_attrs:
            obj = self
            for part in name.split("."):
                obj = getattr(obj, part)
            out[name] = obj.clone()
        return out

    def load_state_dict(self, d: dict) -> None:
        missing = set(self.state_attrs) - set(d)
        if missing:
            raise ValueError(f"task state lacks {sorted(missing)}")
        for name in self.state_attrs:
            *path, last = name.split(".")
            obj = self
            for part in path:
                obj = getattr(obj, part)
            setattr(obj, last, d[name].clone())

    def reset(self, env_ids: torch.Tensor, generator: torch.Generator) -> None:
        raise NotImplementedError

    def after_reset(self, env_ids: torch.Tensor) -> None:
        """Called after the physics state of `env_ids` was replaced from outside (state banks)."""

    def apply_actions(self, actions: torch.Tensor) -> None:
        raise NotImplementedError

    def observe(self) -> torch.Tensor:
        raise NotImplementedError

    def evaluate(self) -> StepResult:
        raise NotImplementedError
