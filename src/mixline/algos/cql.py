"""Conservative Q-learning on SAC (CQL(H), Kumar et al. 2020), and behaviour cloning, for offline
datasets. Read top to bottom: networks, config, one update.

- Actor: tanh-squashed Gaussian, log-std clamped to [-5, 2], with the observation normalizer
  (dataset statistics) inside, so the exported policy takes raw observations.
- Critics: twin Q on (normalized obs, action) with Polyak-averaged targets; deterministic backup
  r + γ(1 - terminal)·min Q'(s', a'), a' ~ π(s') (no entropy in the target; CORL's default).
  Time-outs are not terminals.
- CQL(H), importance sampled: logsumexp over `num_actions` uniform random actions (minus their
  log-density), `num_actions` policy actions at s and at s' (minus log π), all evaluated at s, minus
  Q(s, a_data): the gap each critic is pushed down by, weighted by α′·min_q_weight. With the
  Lagrange form α′ is learned by dual ascent so that the gap settles at `target_gap`.
- SAC entropy temperature α learned toward target entropy −action_dim.
- `bc_steps`: the first updates train the actor by log-likelihood of the dataset actions (warm start).
- Behaviour cloning (`algo: bc`): the same actor, trained by log-likelihood only.
"""
from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from typing import Literal

import torch
from torch import nn

from mixline import distributed
from mixline.algos.networks import mlp
from mixline.algos.normalizer import RunningNorm
from mixline.config import require

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0
EDGE = 1 - 1e-6  # dataset actions at ±1 are pulled inside for atanh


class TanhGaussianActor(nn.Module):
    def __init__(self, obs_dim: int, action_dim: int, hidden: list[int], activation: str, obs_clip: float = 10.0):
        super().__init__()
        self.obs_dim, self.action_dim = obs_dim, action_dim
        self.obs_norm = RunningNorm(obs_dim, clip=obs_clip)
        self.net = mlp([obs_dim, *hidden], activation, 2 * action_dim)

    def _dist(self, obs):
        mu, log_std = self.net(self.obs_norm(obs)).chunk(2, -1)
        return mu, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """Deterministic action tanh(mean) of raw observations (what export ships)."""
        return torch.tanh(self._dist(obs)[0])

    def sample(self, obs: torch.Tensor, n: int | None = None):
        """Actions (B[, n], A) and their log-probabilities (B[, n]) by the reparameterization trick."""
        mu, log_std = self._dist(obs)
        if n is not None:
            mu, log_std = mu.unsqueeze(1).expand(-1, n, -1), log_std.unsqueeze(1).expand(-1, n, -1)
        u = mu + log_std.exp() * torch.randn_like(mu)
        return torch.tanh(u), _squashed_log_prob(u, mu, log_std)

    def log_prob(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        mu, log_std = self._dist(obs)
        u = torch.atanh(actions.clamp(-EDGE, EDGE))
        return _squashed_log_prob(u, mu, log_std)


def _squashed_log_prob(u, mu, log_std):
    z = (u - mu) * torch.exp(-log_std)
    gauss = (-0.5 * z**2 - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
    # log |d tanh(u)/du| = log(1 - tanh²u), written stably
    return gauss - (2 * (math.log(2) - u - nn.functional.softplus(-2 * u))).sum(-1)


class TwinQ(nn.Module):
    def __init__(self, obs_dim: int, action_dim: int, hidden: list[int], activation: str, obs_norm: RunningNorm):
        super().__init__()
        self.obs_norm = obs_norm  # shared with the actor (dataset statistics, fixed)
        self.q1 = mlp([obs_dim + action_dim, *hidden], activation, 1)
        self.q2 = mlp([obs_dim + action_dim, *hidden], activation, 1)

    def forward(self, obs: torch.Tensor, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Q-values (...,) of raw obs (..., O) and actions (..., A) (obs broadcast over sampled actions)."""
        x = self.obs_norm(obs)
        if actions.dim() == x.dim() + 1:
            x = x.unsqueeze(-2).expand(*actions.shape[:-1], -1)
        xa = torch.cat([x, actions], -1)
        return self.q1(xa).squeeze(-1), self.q2(xa).squeeze(-1)


@dataclass(frozen=True)
class CQLConfig:
    algo: Literal["cql", "bc"] = "cql"
    hidden: tuple[int, ...] = (256, 128, 64)  # REFERENCE §2 (SAC)
    activation: Literal["elu", "relu", "tanh", "silu"] = "elu"
    batch_size: int = 1024
    gamma: float = 0.99
    tau: float = 0.005
    actor_lr: float = 3e-5
    critic_lr: float = 3e-4
    alpha_lr: float = 3e-4
    init_alpha: float = 1.0
    num_actions: int = 10  # random and policy actions each, per state, for the CQL logsumexp
    temperature: float = 1.0
    min_q_weight: float = 1.0
    lagrange: bool = True
    target_gap: float = 5.0
    alpha_prime_lr: float = 3e-4
    bc_steps: int = 0  # actor warm start by behaviour cloning
    reward_scale: float = 0.01  # as PPO's: coffee/full pays up to ~70 per step (stage offsets)
    max_grad_norm: float = 0.0  # 0 = no clipping

    def validate(self) -> None:
        for key in ("batch_size", "num_actions"):
            require(getattr(self, key) >= 1, f"config key 'cql.{key}' must be >= 1, got {getattr(self, key)}")
        for key in ("actor_lr", "critic_lr", "alpha_lr", "alpha_prime_lr", "init_alpha", "temperature",
                    "reward_scale"):
            require(getattr(self, key) > 0, f"config key 'cql.{key}' must be > 0, got {getattr(self, key)}")
        require(0 < self.gamma <= 1, f"config key 'cql.gamma' must be in (0, 1], got {self.gamma}")
        require(0 < self.tau <= 1, f"config key 'cql.tau' must be in (0, 1], got {self.tau}")
        require(self.bc_steps >= 0, f"config key 'cql.bc_steps' must be >= 0, got {self.bc_steps}")
        require(len(self.hidden) >= 1 and all(h >= 1 for h in self.hidden),
                f"config key 'cql.hidden' must be a non-empty list of positive sizes, got {self.hidden}")


class CQL:
    """Networks, optimizers and the update. `update(batch)` takes a dict of (B, ...) tensors:
    observations, actions, rewards, next_observations, terminals."""

    def __init__(self, cfg: CQLConfig, obs_dim: int, action_dim: int):
        self.cfg, self.action_dim = cfg, action_dim
        h = list(cfg.hidden)
        self.actor = TanhGaussianActor(obs_dim, action_dim, h, cfg.activation)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=cfg.actor_lr)
        self.steps = 0
        if cfg.algo == "bc":
            return
        self.critic = TwinQ(obs_dim, action_dim, h, cfg.activation, self.actor.obs_norm)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.critic_target.obs_norm = self.actor.obs_norm  # one normalizer for all networks
        critic_params = list(self.critic.q1.parameters()) + list(self.critic.q2.parameters())
        self.critic_opt = torch.optim.Adam(critic_params, lr=cfg.critic_lr)
        self.log_alpha = torch.tensor(math.log(cfg.init_alpha), requires_grad=True)
        self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=cfg.alpha_lr)
        self.log_alpha_prime = torch.zeros((), requires_grad=True)
        self.alpha_prime_opt = torch.optim.Adam([self.log_alpha_prime], lr=cfg.alpha_prime_lr)

    # -- state ------------------------------------------------------------------------------
    def modules(self) -> dict:
        out = {"actor": self.actor, "actor_opt": self.actor_opt}
        if self.cfg.algo == "cql":
            out.update({"critic": self.critic, "critic_target": self.critic_target, "critic_opt": self.critic_opt,
                        "alpha_opt": self.alpha_opt, "alpha_prime_opt": self.alpha_prime_opt})
        return out

    def state_dict(self) -> dict:
        d = {k: m.state_dict() for k, m in self.modules().items()}
        d["steps"] = self.steps
        if self.cfg.algo == "cql":
            d["log_alpha"], d["log_alpha_prime"] = self.log_alpha.detach().clone(), self.log_alpha_prime.detach().clone()
        return d

    def load_state_dict(self, d: dict) -> None:
        for k, m in self.modules().items():
            m.load_state_dict(d[k])
        self.steps = int(d["steps"])
        if self.cfg.algo == "cql":
            with torch.no_grad():
                self.log_alpha.copy_(d["log_alpha"])
                self.log_alpha_prime.copy_(d["log_alpha_prime"])

    # -- update -----------------------------------------------------------------------------
    def parameters(self) -> list[torch.Tensor]:
        """Every learned tensor (networks, target networks, temperatures): what ranks must agree on."""
        mods = [self.actor] + ([self.critic, self.critic_target] if self.cfg.algo == "cql" else [])
        ps = [t for m in mods for t in list(m.parameters()) + list(m.buffers())]
        return ps + ([self.log_alpha, self.log_alpha_prime] if self.cfg.algo == "cql" else [])

    def _step(self, opt, loss, params) -> None:
        params = list(params)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        distributed.average_gradients(params)  # torchrun: data-parallel over dataset shards
        if self.cfg.max_grad_norm > 0:
            nn.utils.clip_grad_norm_(params, self.cfg.max_grad_norm)
        opt.step()

    def update(self, b: dict[str, torch.Tensor]) -> dict[str, float]:
        self.steps += 1
        if self.cfg.algo == "bc":
            loss = -self.actor.log_prob(b["observations"], b["actions"]).mean()
            self._step(self.actor_opt, loss, self.actor.parameters())
            return {"loss/actor": loss.item()}
        cfg = self.cfg
        obs, act, nxt = b["observations"], b["actions"], b["next_observations"]
        reward = b["rewards"] * cfg.reward_scale
        alpha = self.log_alpha.exp().detach()

        # actor and temperature
        pi, logp = self.actor.sample(obs)
        if self.steps <= cfg.bc_steps:
            actor_loss = (alpha * logp - self.actor.log_prob(obs, act)).mean()
        else:
            actor_loss = (alpha * logp - torch.min(*self.critic(obs, pi))).mean()
        self._step(self.actor_opt, actor_loss, self.actor.parameters())
        alpha_loss = -(self.log_alpha * (logp.detach() - self.action_dim)).mean()  # target entropy -A
        self._step(self.alpha_opt, alpha_loss, [self.log_alpha])

        # critics: Bellman error
        with torch.no_grad():
            a2, _ = self.actor.sample(nxt)
            target = reward + cfg.gamma * (1.0 - b["terminals"].float()) * torch.min(*self.critic_target(nxt, a2))
        q1, q2 = self.critic(obs, act)
        bellman = 0.5 * ((q1 - target) ** 2).mean() + 0.5 * ((q2 - target) ** 2).mean()

        # CQL(H) gap, importance sampled
        n, bsz = cfg.num_actions, obs.shape[0]
        rand = torch.rand((bsz, n, self.action_dim)) * 2 - 1
        with torch.no_grad():
            a_cur, logp_cur = self.actor.sample(obs, n)
            a_nxt, logp_nxt = self.actor.sample(nxt, n)
        uniform_logp = self.action_dim * math.log(0.5)
        gaps = []
        for q_data, q_rand, q_cur, q_nxt in zip((q1, q2), *[self.critic(obs, a) for a in (rand, a_cur, a_nxt)]):
            cat = torch.cat([q_rand - uniform_logp, q_nxt - logp_nxt, q_cur - logp_cur], 1)
            gaps.append((torch.logsumexp(cat / cfg.temperature, 1) * cfg.temperature - q_data).mean())
        gap = torch.stack(gaps)  # (2,) one per critic
        if cfg.lagrange:
            alpha_prime = self.log_alpha_prime.exp().clamp(0.0, 1e6)
            cql = (alpha_prime.detach() * cfg.min_q_weight * (gap - cfg.target_gap)).sum()
            ap_loss = -(alpha_prime * cfg.min_q_weight * (gap.detach() - cfg.target_gap)).mean()
            self._step(self.alpha_prime_opt, ap_loss, [self.log_alpha_prime])
        else:
            alpha_prime = torch.ones(())
            cql = cfg.min_q_weight * gap.sum()
        self._step(self.critic_opt, bellman + cql, self.critic.parameters())

        # targets
        with torch.no_grad():
            for p, tp in zip(self.critic.parameters(), self.critic_target.parameters()):
                tp.lerp_(p, cfg.tau)
        return {"loss/actor": actor_loss.item(), "loss/bellman": bellman.item(), "loss/cql": cql.item(),
                "cql/gap": gap.mean().item(), "cql/alpha_prime": alpha_prime.item(), "sac/alpha": alpha.item(),
                "q/data_mean": q1.mean().item(), "q/target_mean": target.mean().item(),
                "sac/entropy": -logp.mean().item()}
