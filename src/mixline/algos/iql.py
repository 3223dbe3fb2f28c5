"""Implicit Q-learning (IQL, Kostrikov et al. 2021) for offline datasets, beside CQL with the same
interface (`update`, `state_dict`, `actor`, `parameters`) and the same networks: read top to bottom.

- Value V(s): an MLP on the normalized observation, fitted by expectile regression (`expectile` τ)
  to min_k Q'_k(s, a) of the target critics at the dataset's actions: an upper expectile of the
  returns the data's own actions reach, without ever querying an action the data do not hold.
- Critics: the twin Q ensemble of CQL (`QEnsemble`), fitted to r + γ(1 − terminal)·V(s'), with
  Polyak-averaged targets (time-outs are not terminals).
- Policy extraction by advantage-weighted regression: the actor maximises
  exp(β·(Q'(s, a) − V(s))), clipped at `max_weight`, times log π(a | s) of the dataset action. π is a
  Gaussian around the actor's deterministic action tanh(mean) (CORL's form; the squashed density
  would be dominated by dataset actions at ±1), so the exported policy is the same module as CQL's.
  With `awr_loss: mse` the weights multiply the squared error of tanh(mean) to the dataset action
  instead (CORL's deterministic IQL; with all weights equal it is the BC loss).
- `update` returns detached 0-dim tensors (no host read per update), as CQL's does.
"""
from __future__ import annotations

import math

import torch

from mixline.algos.cql import (
    CQLConfig,
    action_error,
    adam,
    advantage_weights,
    build_actor,
    build_critics,
    compiled,
    gradient_step,
    joint_step,
    weight_stats,
)
from mixline.algos.networks import mlp
from mixline.algos.normalizer import RunningNorm


def expectile_loss(diff: torch.Tensor, expectile: float) -> torch.Tensor:
    """Mean of |τ − 1(diff < 0)|·diff²: τ weighs targets above the estimate, 1 − τ those below."""
    weight = torch.where(diff < 0, 1.0 - expectile, expectile)
    return (weight * diff**2).mean()


class ValueNet(torch.nn.Module):
    def __init__(self, obs_dim: int, hidden: list[int], activation: str, obs_norm: RunningNorm):
        super().__init__()
        self.obs_norm = obs_norm  # the actor's (dataset statistics, fixed)
        self.net = mlp([obs_dim, *hidden], activation, 1)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(self.obs_norm(obs)).squeeze(-1)


class IQL:
    """Networks, optimizers and the update. `update(batch)` takes a dict of (B, ...) tensors:
    observations, actions, rewards, next_observations, terminals."""

    def __init__(self, cfg: CQLConfig, obs_dim: int, action_dim: int, device="cpu"):
        self.cfg, self.action_dim = cfg, action_dim
        self.actor, self.actor_opt = build_actor(cfg, obs_dim, action_dim, device)
        self.critic, self.critic_target, self.critic_opt = build_critics(cfg, obs_dim, action_dim, self.actor.obs_norm)
        self.value = ValueNet(obs_dim, list(cfg.hidden), cfg.activation, self.actor.obs_norm).to(device)
        self.value_opt = adam(cfg, self.value.parameters(), cfg.critic_lr)
        # what `update` calls: the two losses, each torch.compile'd whole with cql.compile (the
        # modules stay eager)
        self._value_loss = compiled(cfg, self.value_loss)
        self._critic_and_actor_losses = compiled(cfg, self.critic_and_actor_losses)
        self.steps = 0

    # -- state ------------------------------------------------------------------------------
    def modules(self) -> dict:
        return {"actor": self.actor, "actor_opt": self.actor_opt, "critic": self.critic,
                "critic_target": self.critic_target, "critic_opt": self.critic_opt, "value": self.value,
                "value_opt": self.value_opt}

    def state_dict(self) -> dict:
        return {**{k: m.state_dict() for k, m in self.modules().items()}, "steps": self.steps}

    def load_state_dict(self, d: dict) -> None:
        for k, m in self.modules().items():
            m.load_state_dict(d[k])
        self.steps = int(d["steps"])

    def parameters(self) -> list[torch.Tensor]:
        """Every learned tensor (networks and target networks): what ranks must agree on."""
        mods = (self.actor, self.critic, self.critic_target, self.value)
        return [t for m in mods for t in list(m.parameters()) + list(m.buffers())]

    # -- losses -----------------------------------------------------------------------------
    def log_prob(self, obs: torch.Tensor, actions: torch.Tensor, dist=None) -> torch.Tensor:
        """log N(actions; tanh(mean(obs)), std(obs)) summed over action dims; `dist`: (mean, log_std)
        of `obs` when already computed."""
        mu, log_std = dist if dist is not None else self.actor._dist(obs)
        z = (actions - torch.tanh(mu)) * torch.exp(-log_std)
        return (-0.5 * z**2 - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)

    @torch.no_grad()
    def advantages(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """min_k Q'_k(s, a) − V(s) with the current networks (the update weighs the data's actions
        by the same difference, with V before its own step)."""
        return self.critic_target(obs, actions).min(0).values - self.value(obs)

    def value_loss(self, obs: torch.Tensor, act: torch.Tensor):
        """(expectile loss of V(s) to min_k Q'_k(s, a) at the data's actions, that target, V(s))."""
        with torch.no_grad():
            q_target = self.critic_target(obs, act).min(0).values  # (B,)
        v = self.value(obs)
        return expectile_loss(q_target - v, self.cfg.expectile), q_target, v

    def critic_and_actor_losses(self, b: dict[str, torch.Tensor], q_target: torch.Tensor, v: torch.Tensor):
        """The critics' Bellman loss through V(s') (V after its own step: one-step backups, never
        through an action the data do not hold) and the actor's advantage-weighted regression on
        the data's actions, with A = q_target − V(s) before V's step. Disjoint networks: one backward."""
        cfg, obs, act = self.cfg, b["observations"], b["actions"]
        with torch.no_grad():
            target = (b["rewards"] * cfg.reward_scale
                      + cfg.gamma * (1.0 - b["terminals"].float()) * self.value(b["next_observations"]))
        q_data = self.critic(obs, act)  # (E, B)
        bellman = 0.5 * ((q_data - target) ** 2).mean(1).sum()
        adv = q_target - v.detach()
        weight = advantage_weights(adv, cfg)
        dist = self.actor._dist(obs)
        if cfg.awr_loss == "mse":
            actor_loss = (weight * action_error(dist[0], act)).mean()
        else:
            actor_loss = -(weight * self.log_prob(obs, act, dist)).mean()
        stats = {"loss/actor": actor_loss, "loss/bellman": bellman, "q/data_mean": q_data[0].mean(),
                 "q/target_mean": target.mean(), **weight_stats("iql", adv, weight, cfg.max_weight)}
        return bellman, actor_loss, stats

    def update(self, b: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        self.steps += 1
        clip = self.cfg.max_grad_norm
        value_loss, q_target, v = self._value_loss(b["observations"], b["actions"])
        gradient_step(self.value_opt, value_loss, self.value.parameters(), clip)
        bellman, actor_loss, stats = self._critic_and_actor_losses(b, q_target, v)
        joint_step(bellman + actor_loss, [(self.critic_opt, self.critic.parameters()),
                                          (self.actor_opt, self.actor.parameters())], clip)
        with torch.no_grad():
            torch._foreach_lerp_(list(self.critic_target.parameters()), list(self.critic.parameters()),
                                 self.cfg.tau)
        stats = {**stats, "loss/value": value_loss, "iql/v_mean": v.mean()}
        return {k: s.detach() for k, s in stats.items()}
