"""Actor-critic model: observation normalizer, MLP trunk(s), Gaussian head with a
state-independent log-std, and a value head predicting normalized returns: one value for the
team, or one per credit group (per-arm credit: each arm's value of its own share of the reward).

`forward(obs)` is the deterministic policy (the action mean) with the normalizer applied, which is
what TorchScript/ONNX export ships; `distribution`/`value` serve training.
"""
from __future__ import annotations

import math

import torch
from torch import nn

from mixline.algos.normalizer import RunningNorm

ACTIVATIONS = {"elu": nn.ELU, "relu": nn.ReLU, "tanh": nn.Tanh, "silu": nn.SiLU}


def mlp(sizes: list[int], activation: str, out_dim: int | None = None) -> nn.Sequential:
    layers: list[nn.Module] = []
    for a, b in zip(sizes[:-1], sizes[1:]):
        layers += [nn.Linear(a, b), ACTIVATIONS[activation]()]
    if out_dim is not None:
        layers.append(nn.Linear(sizes[-1], out_dim))
    return nn.Sequential(*layers)


class ActorCritic(nn.Module):
    """`groups` (separate networks only): one actor MLP per action group (arm), each seeing the whole
    observation and producing its group's columns. An arm whose dims are masked out of the loss
    (locked by wait training) then gets no gradient at all, so training one arm cannot overwrite
    what another has learned (with one actor MLP for all 18 actions it does: measured in
    docs/notebook/2026-12-17-and-before.md).

    `credit` (optional): action columns per value output. Each value column k then estimates the
    return of reward k, and PPO trains the log-probability of credit group k's columns on advantage
    k only. Default: one value, all columns."""

    def __init__(self, obs_dim: int, action_dim: int, hidden: list[int], activation: str = "elu",
                 shared: bool = True, init_log_std: float = 0.0, obs_clip: float = 5.0,
                 groups: list[list[int]] | None = None, credit: list[list[int]] | None = None):
        super().__init__()
        self.obs_dim, self.action_dim, self.shared = obs_dim, action_dim, shared
        if groups is not None and shared:
            raise ValueError("per-arm actors need separate actor and critic networks (shared: false)")
        if groups is not None and sorted(c for g in groups for c in g) != list(range(action_dim)):
            raise ValueError(f"action groups {groups} must partition the {action_dim} action columns")
        self.groups = groups
        credit = credit or [list(range(action_dim))]
        if any(not 0 <= c < action_dim for g in credit for c in g):
            raise ValueError(f"credit groups {credit} name columns outside the {action_dim} actions")
        matrix = torch.zeros(action_dim, len(credit))
        for k, cols in enumerate(credit):
            matrix[cols, k] = 1.0
        self.register_buffer("credit", matrix, persistent=False)  # (action_dim, value_dim)
        self.value_dim = k = len(credit)
        self.obs_norm = RunningNorm(obs_dim, clip=obs_clip)
        self.value_norm = RunningNorm(k, clip=math.inf)
        sizes = [obs_dim, *hidden]
        if shared:
            self.trunk = mlp(sizes, activation)
            self.mu = nn.Linear(hidden[-1], action_dim)
            self.v = nn.Linear(hidden[-1], k)
        elif groups is not None:
            self.actors = nn.ModuleList(mlp(sizes, activation, len(g)) for g in groups)
            order = torch.tensor([c for g in groups for c in g])
            self.register_buffer("column_of", torch.argsort(order), persistent=False)  # concat -> columns
            self.critic = mlp(sizes, activation, k)
        else:
            self.actor = mlp(sizes, activation, action_dim)
            self.critic = mlp(sizes, activation, k)
        self.log_std = nn.Parameter(torch.full((action_dim,), float(init_log_std)))
        self._init_heads()

    def _init_heads(self) -> None:
        # Small output layers: initial means near 0 and values near 0 (normalized).
        if self.shared:
            layers = (self.mu, self.v)
        else:
            actors = list(self.actors) if self.groups is not None else [self.actor]
            layers = tuple(a[-1] for a in actors) + (self.critic[-1],)
        for layer in layers:
            nn.init.orthogonal_(layer.weight, gain=0.01)
            nn.init.zeros_(layer.bias)

    def heads(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(action mean, normalized values (N, value_dim)) of raw observations."""
        x = self.obs_norm(obs)
        if self.shared:
            h = self.trunk(x)
            return self.mu(h), self.v(h)
        return self._actor(x), self.critic(x)

    def _actor(self, x: torch.Tensor) -> torch.Tensor:
        if self.groups is None:
            return self.actor(x)
        return torch.cat([a(x) for a in self.actors], -1).index_select(-1, self.column_of)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        x = self.obs_norm(obs)
        return self.mu(self.trunk(x)) if self.shared else self._actor(x)

    def mean_and_value(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(action mean, values (N, value_dim) in reward units) of raw observations."""
        mu, value_n = self.heads(obs)
        return mu, self.value_norm.denormalize(value_n)

    def value(self, obs: torch.Tensor) -> torch.Tensor:
        """Values (N, value_dim) in reward units (denormalized)."""
        return self.mean_and_value(obs)[1]

    @property
    def std(self) -> torch.Tensor:
        return self.log_std.exp()


def gaussian_log_prob(actions: torch.Tensor, mean: torch.Tensor, log_std: torch.Tensor,
                      mask: torch.Tensor, credit: torch.Tensor | None = None) -> torch.Tensor:
    """Diagonal-Gaussian log-density summed over the unmasked action dims: (N,), or (N, K) sums per
    credit group with `credit` (action_dim, K) (the model's `credit` matrix)."""
    z = (actions - mean) * torch.exp(-log_std)
    per_dim = (-0.5 * z**2 - log_std - 0.5 * math.log(2 * math.pi)) * mask
    return per_dim.sum(-1) if credit is None else per_dim @ credit.to(per_dim.dtype)


def gaussian_entropy(log_std: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    return ((0.5 + 0.5 * math.log(2 * math.pi) + log_std) * mask).sum(-1)


def gaussian_kl(mu_old, log_std_old, mu, log_std, mask) -> torch.Tensor:
    """KL(old ‖ new) over the unmasked dims (N,)."""
    var_old, var = torch.exp(2 * log_std_old), torch.exp(2 * log_std)
    kl = log_std - log_std_old + (var_old + (mu_old - mu) ** 2) / (2 * var) - 0.5
    return (kl * mask).sum(-1)
