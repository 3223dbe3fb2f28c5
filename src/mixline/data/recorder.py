"""`EpisodeRecorder`: cuts a batched env's step stream into whole episodes.

Every step is written for all envs at once into (max_len + 1, N, ...) numpy buffers at each env's
own write position (one fancy-indexed assignment per field, no loop over envs); only the episodes
that end in a step are copied out, one slice each. An episode of L steps has L + 1 observations:
the first after its reset and the last its final observation (`info["final_obs"]`), so
observations[t + 1] is what actions[t] led to (the D4RL / Minari alignment).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch


@dataclass
class Episode:
    observations: np.ndarray  # (L + 1, obs_dim) float32
    actions: np.ndarray  # (L, action_dim) float32
    rewards: np.ndarray  # (L,) float32
    terminations: np.ndarray  # (L,) bool: failure or success end
    truncations: np.ndarray  # (L,) bool: time-out
    stage: np.ndarray  # (L,) int64: stage reached after each step (coffee/full; 0 elsewhere)
    source: np.ndarray  # (L,) int64: index of the actor that chose each action
    success: bool
    env_id: int
    seed: int  # the env seed of the batch it was collected in

    def __len__(self) -> int:
        return len(self.actions)


def _np(x) -> np.ndarray:
    return x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)


class EpisodeRecorder:
    def __init__(self, num_envs: int, obs_dim: int, action_dim: int, max_len: int, seed: int = 0):
        n, h = num_envs, max_len + 1
        self.obs = np.zeros((h, n, obs_dim), np.float32)
        self.actions = np.zeros((h, n, action_dim), np.float32)
        self.rewards = np.zeros((h, n), np.float32)
        self.terminated = np.zeros((h, n), bool)
        self.truncated = np.zeros((h, n), bool)
        self.stage = np.zeros((h, n), np.int64)
        self.source = np.zeros((h, n), np.int64)
        self.pos = np.zeros(n, np.int64)
        self.cols = np.arange(n)
        self.max_len, self.seed = max_len, seed

    def start(self, obs) -> None:
        """The batch's first observations (after env.reset())."""
        self.pos[:] = 0
        self.obs[0] = _np(obs)

    def add(self, actions, reward, terminated, truncated, info: dict, next_obs, source=None) -> list[Episode]:
        """Record one batch step; returns the episodes that ended in it."""
        p, c = self.pos, self.cols
        if int(p.max()) >= self.max_len:
            raise RuntimeError(f"an episode ran past max_len={self.max_len} steps; raise the recorder's max_len")
        done = _np(info["done"])
        final = _np(info["final_obs"]) if "final_obs" in info else None
        nxt = _np(next_obs)
        self.actions[p, c] = _np(actions)
        self.rewards[p, c] = _np(reward)
        self.terminated[p, c] = _np(terminated)
        self.truncated[p, c] = _np(truncated)
        stage = info.get("stage_reached")
        self.stage[p, c] = 0 if stage is None else _np(stage)
        self.source[p, c] = 0 if source is None else _np(source)
        self.obs[p + 1, c] = np.where(done[:, None], final, nxt) if final is not None else nxt
        self.pos += 1
        out = []
        if done.any():
            success = _np(info["success"])
            for i in np.flatnonzero(done):
                L = int(self.pos[i])
                out.append(Episode(self.obs[:L + 1, i].copy(), self.actions[:L, i].copy(),
                                   self.rewards[:L, i].copy(), self.terminated[:L, i].copy(),
                                   self.truncated[:L, i].copy(), self.stage[:L, i].copy(),
                                   self.source[:L, i].copy(), bool(success[i]), int(i), self.seed))
            self.pos[done] = 0
            self.obs[0, done] = nxt[done]  # the next episode starts from the reset observation
        return out
