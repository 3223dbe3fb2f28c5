"""Rollout storage of a batched on-policy run and generalized advantage estimation."""
from __future__ import annotations

import torch


def gae(rewards: torch.Tensor, values: torch.Tensor, dones: torch.Tensor, last_values: torch.Tensor,
        gamma: float, lam: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Advantages and returns (T, N[, K]) from rewards and values V(s_t) (T, N[, K]: K reward streams,
    e.g. one per arm) and episode ends (T, N).

    `dones[t]` marks that s_{t+1} starts a new episode (terminated or truncated), so nothing is
    carried across it. Time-outs are not failures: the caller adds γ·V(final observation) to the
    reward of a truncated step (the bootstrap), which this recursion then treats like any reward."""
    T = rewards.shape[0]
    adv = torch.zeros_like(rewards)
    running = torch.zeros_like(last_values)
    for t in reversed(range(T)):
        next_v = last_values if t == T - 1 else values[t + 1]
        live = (1.0 - dones[t].to(rewards.dtype)).reshape(running.shape[:1] + (1,) * (running.dim() - 1))
        delta = rewards[t] + gamma * next_v * live - values[t]
        running = delta + gamma * lam * live * running
        adv[t] = running
    return adv, adv + values


class RolloutStorage:
    """(T, N, ...) buffers filled step by step; `flat()` views them as (T·N, ...) for minibatches.
    log_prob, values and rewards have `value_dim` columns (one per credit group)."""

    FIELDS = ("obs", "actions", "loss_mask", "log_prob", "mu", "values", "rewards", "dones")

    def __init__(self, horizon: int, num_envs: int, obs_dim: int, action_dim: int, device, value_dim: int = 1):
        T, N = horizon, num_envs
        z = lambda *s, dtype=torch.float32: torch.zeros((T, N, *s), dtype=dtype, device=device)
        self.obs, self.actions, self.loss_mask = z(obs_dim), z(action_dim), z(action_dim)
        self.log_prob, self.mu, self.values, self.rewards = z(value_dim), z(action_dim), z(value_dim), z(value_dim)
        self.dones = z(dtype=torch.bool)
        self.horizon, self.num_envs, self.step = T, N, 0

    def add(self, **fields) -> None:
        if self.step >= self.horizon:
            raise RuntimeError("rollout storage is full; call clear() after the update")
        for name in self.FIELDS:
            getattr(self, name)[self.step] = fields[name]
        self.step += 1

    def clear(self) -> None:
        self.step = 0

    def flat(self, **extra: torch.Tensor) -> dict[str, torch.Tensor]:
        out = {name: getattr(self, name).flatten(0, 1) for name in self.FIELDS}
        out.update({k: v.flatten(0, 1) for k, v in extra.items()})
        return out
