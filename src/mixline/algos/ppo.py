"""PPO for batched torch envs (clipped surrogate, clipped value loss on normalized returns,
adaptive-KL learning rate, bounds loss on action means, gradient clipping).

The update reads a `RolloutStorage` whose `loss_mask` marks, per step and action dim, which actions
the policy is trained on: arms locked or waiting (wait training) and dims the env overrides (the
auto gripper) are left out of log-probabilities, entropy, KL and the bounds loss.

CQL+PPO (`cql: true`, `mixline train --algo ppo_cql`): the value loss adds
α′·max(E_{s∼ρ}[V(s)] − E_{s∼D}[V(s)] − cql_target, 0) on normalized values, ρ = the minibatch's
on-policy states, D = states of an offline dataset (`cql_dataset`, a `mixline collect` folder), of
the warm start's expert demonstrations (`cql_dataset: demonstrations`) or, without either, of the
agent's own last `cql_memory` rollouts; α′ ≥ 0 by dual ascent (it grows while the gap exceeds the
target; `cql/bound_fraction`: how often the gap exceeded τ, i.e. the constraint bound). Only a
violation is penalised (max(·, 0)): V is fitted on ρ alone, so the linear Lagrangian
(`cql_penalty: linear`, DESIGN.md's literal form, kept for the record) raises V(D) without bound
when D is off-policy. With D drawn from the policy itself the gap is zero in expectation: α′ does
not grow and only the minibatch noise of the gap is penalised.

Credit (`credit: per_arm`): the env reports each arm's share of the reward (info["group_reward"]),
the critic has one value per arm, GAE runs per arm, and each arm's log-probability ratio is clipped
and weighted by its own advantage: the surrogate is the sum of one PPO objective per arm. With one
team reward an arm's advantage carries the other arm's luck (measured in docs/notebook/2026-12-17-and-before.md).
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from typing import Literal

import torch
from torch import nn

from mixline import distributed
from mixline.algos.networks import ActorCritic, gaussian_entropy, gaussian_kl, gaussian_log_prob
from mixline.algos.storage import RolloutStorage, gae
from mixline.config import ConfigError, require

DEMONSTRATIONS = "demonstrations"  # ppo.cql_dataset: D = the warm start's expert states


@dataclass(frozen=True)
class PPOConfig:
    # model (REFERENCE §2: rl_games shared MLP, ELU, log-std init 0)
    hidden: tuple[int, ...] = (256, 128, 64)
    activation: Literal["elu", "relu", "tanh", "silu"] = "elu"
    shared: bool = True
    actor_per_arm: bool = False  # one actor MLP per action group (needs shared: false); see ActorCritic
    credit: Literal["team", "per_arm"] = "team"  # one advantage for all actions, or one per action group
    init_log_std: float = 0.0
    # rollout and loss
    horizon: int = 32  # steps per env per iteration
    epochs: int = 8
    minibatches: int = 4
    gamma: float = 0.99
    lam: float = 0.95
    reward_scale: float = 0.01
    clip: float = 0.2
    value_clip: float = 0.2  # on normalized values; 0 = no value clipping
    value_coef: float = 4.0
    entropy_coef: float = 0.0
    bounds_coef: float = 1e-4
    soft_bound: float = 1.1
    max_grad_norm: float = 1.0
    normalize_advantage: bool = True
    # learning rate
    lr: float = 5e-4
    lr_schedule: Literal["adaptive", "fixed"] = "adaptive"
    kl_target: float = 0.008
    lr_min: float = 1e-5
    lr_max: float = 1e-2
    # CQL+PPO (see the module docstring)
    cql: bool = False
    cql_dataset: str = ""  # "": own rollouts; DEMONSTRATIONS: the warm start's; else a dataset folder
    cql_target: float = 0.0  # τ, in normalized value units
    cql_penalty: Literal["violation", "linear"] = "violation"  # linear: DESIGN.md's literal α′·(gap − τ)
    cql_alpha_lr: float = 1e-3
    cql_batch: int = 256  # offline states per minibatch
    cql_memory: int = 10  # iterations of own rollouts kept as D when there is no dataset
    # speed (results equal within floating-point tolerance: tests/test_ppo.py)
    fused_optimizer: bool = True  # Adam's fused kernel; false: PyTorch's per-parameter loop
    compile: bool = False  # torch.compile the minibatch loss, forward and backward (~10 s at the first update)

    def validate(self) -> None:
        for key in ("horizon", "epochs", "minibatches"):
            require(getattr(self, key) >= 1, f"config key 'ppo.{key}' must be >= 1, got {getattr(self, key)}")
        require(len(self.hidden) >= 1 and all(h >= 1 for h in self.hidden),
                f"config key 'ppo.hidden' must be a non-empty list of positive sizes, got {self.hidden}")
        require(0 < self.gamma <= 1, f"config key 'ppo.gamma' must be in (0, 1], got {self.gamma}")
        require(0 <= self.lam <= 1, f"config key 'ppo.lam' must be in [0, 1], got {self.lam}")
        require(self.lr > 0, f"config key 'ppo.lr' must be > 0, got {self.lr}")
        require(self.clip > 0, f"config key 'ppo.clip' must be > 0, got {self.clip}")
        require(self.kl_target > 0, f"config key 'ppo.kl_target' must be > 0, got {self.kl_target}")
        require(0 < self.lr_min <= self.lr_max, "config keys 'ppo.lr_min' <= 'ppo.lr_max' must hold")
        require(not (self.actor_per_arm and self.shared),
                "config key 'ppo.actor_per_arm' needs 'ppo.shared: false' (separate actor and critic)")
        require(self.reward_scale > 0, f"config key 'ppo.reward_scale' must be > 0, got {self.reward_scale}")
        require(self.credit in ("team", "per_arm"),
                f"config key 'ppo.credit' must be team or per_arm, got {self.credit!r}")
        require(self.cql_penalty in ("violation", "linear"),
                f"config key 'ppo.cql_penalty' must be violation or linear, got {self.cql_penalty!r}")
        require(self.cql_alpha_lr > 0, f"config key 'ppo.cql_alpha_lr' must be > 0, got {self.cql_alpha_lr}")
        require(self.cql_batch >= 1 and self.cql_memory >= 1,
                "config keys 'ppo.cql_batch', 'ppo.cql_memory' must be >= 1")

    def build_model(self, obs_dim: int, action_dim: int, obs_clip: float = 5.0,
                    groups: dict[str, list[int]] | None = None) -> ActorCritic:
        arms = [list(g) for g in groups.values()] if groups else None
        if self.credit == "per_arm" and not arms:
            raise ConfigError("config key 'ppo.credit: per_arm' needs a task with action groups (arms)")
        return ActorCritic(obs_dim, action_dim, list(self.hidden), self.activation, self.shared,
                           self.init_log_std, obs_clip, arms if self.actor_per_arm else None,
                           arms if self.credit == "per_arm" else None)


def adapt_lr(lr: float, kl: float, cfg: PPOConfig) -> float:
    """rsl_rl's rule: ÷1.5 above 2·KL*, ×1.5 below KL*/2, kept within [lr_min, lr_max]."""
    if kl > 2.0 * cfg.kl_target:
        lr = lr / 1.5
    elif kl < 0.5 * cfg.kl_target:
        lr = lr * 1.5
    return min(max(lr, cfg.lr_min), cfg.lr_max)


@dataclass
class PPO:
    model: ActorCritic
    cfg: PPOConfig
    lr: float = field(init=False)

    def __post_init__(self):
        self.lr = self.cfg.lr
        self.skipped_steps = 0  # minibatch steps dropped for a non-finite loss or gradient (whole run)
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=self.lr, fused=self.cfg.fused_optimizer or None)
        self._losses = torch.compile(self.losses, dynamic=False) if self.cfg.compile else self.losses
        if self.cfg.cql:
            self.log_alpha_prime = torch.zeros((), requires_grad=True)
            self.alpha_opt = torch.optim.Adam([self.log_alpha_prime], lr=self.cfg.cql_alpha_lr)
            self.offline_obs: torch.Tensor | None = None  # D from a dataset; else the rollout memory
            self.memory: list[torch.Tensor] = []

    # -- CQL+PPO: the offline state distribution D -----------------------------------------------
    def remember(self, obs: torch.Tensor) -> None:
        """Keep a rollout's observations as D for later updates (when there is no dataset)."""
        if self.cfg.cql and self.offline_obs is None:
            self.memory = [*self.memory, obs.reshape(-1, obs.shape[-1]).detach().clone()][-self.cfg.cql_memory:]

    def _offline_states(self, generator: torch.Generator) -> torch.Tensor | None:
        pool = self.offline_obs if self.offline_obs is not None else (torch.cat(self.memory) if self.memory else None)
        if pool is None:
            return None
        idx = torch.randint(len(pool), (self.cfg.cql_batch,), generator=generator, device=pool.device)
        return pool[idx]

    def cql_state_dict(self) -> dict:
        return {"log_alpha_prime": self.log_alpha_prime.detach().clone(), "alpha_opt": self.alpha_opt.state_dict(),
                "memory": list(self.memory)} if self.cfg.cql else {}

    def load_cql_state_dict(self, d: dict) -> None:
        if self.cfg.cql and d:
            with torch.no_grad():
                self.log_alpha_prime.copy_(d["log_alpha_prime"])
            self.alpha_opt.load_state_dict(d["alpha_opt"])
            self.memory = list(d["memory"])

    def returns(self, storage: RolloutStorage, last_values: torch.Tensor):
        return gae(storage.rewards, storage.values, storage.dones, last_values, self.cfg.gamma, self.cfg.lam)

    def update(self, storage: RolloutStorage, advantages: torch.Tensor, returns: torch.Tensor,
               generator: torch.Generator, train_actor: bool = True, frozen: list[list[int]] = ()) -> dict[str, float]:
        """Epochs × minibatches of gradient steps; returns mean losses and statistics. With
        `train_actor` false only the critic learns (the actor's loss terms weigh 0, so its gradients
        and Adam moments stay exactly 0, and the learning rate is not adapted to a KL of 0).
        `frozen`: the action columns of each arm locked by wait training; their log-stds, and with
        per-arm actors their actor networks, stay bit-identical (their loss terms are masked, and a zero gradient
        alone would still move them by Adam's moments from an earlier phase)."""
        cfg, model = self.cfg, self.model
        self._frozen = self._frozen_params(list(frozen))
        vn = model.value_norm
        vn.update(returns.reshape(-1, model.value_dim))  # value targets in the (updated) normalized space
        data = storage.flat(advantages=advantages, returns=returns)
        if cfg.normalize_advantage:  # per credit group
            a = data["advantages"]
            data["advantages"] = (a - a.mean(0)) / (a.std(0) + 1e-8)
        data["target_n"], data["old_value_n"] = vn(data["returns"]), vn(data["values"])  # clip is inf
        self._old_log_std = model.log_std.detach().clone()  # the std the rollout sampled with
        actor_weight = torch.tensor(float(train_actor), device=data["obs"].device)
        rows: list[torch.Tensor] = []  # one row of STATS per minibatch step, read once at the end
        lrs, skipped = [], 0
        for mb in self.minibatches(data, generator):
            mb["old_log_std"], mb["actor_weight"] = self._old_log_std, actor_weight
            if cfg.cql:
                mb["offline_obs"] = self._offline_states(generator)
            row, ok = self._step(mb, adapt=train_actor)
            rows.append(row)
            lrs.append(self.lr)
            skipped += not ok
        means = torch.stack(rows).nanmean(0).tolist()  # CQL columns are NaN while D is still empty
        out = {k: v for k, v in zip(self._stat_names(), means) if not math.isnan(v)}
        out.update({"ppo/lr_mean": sum(lrs) / len(lrs), "ppo/skipped_steps": float(skipped)})  # a count
        out["lr"] = self.lr  # after the last minibatch (what the next update starts from)
        return out

    def minibatches(self, data: dict[str, torch.Tensor], generator: torch.Generator):
        """Epochs × minibatches of {key: rows} of the MINIBATCH_KEYS (a fresh permutation per
        epoch). The keys sit side by side in one tensor, so each minibatch is one gather instead
        of one per key; its tensors are column views of that gather."""
        cfg = self.cfg
        widths = {k: data[k].reshape(data[k].shape[0], -1).shape[1] for k in self.MINIBATCH_KEYS}
        packed = torch.cat([data[k].reshape(data[k].shape[0], -1) for k in self.MINIBATCH_KEYS], 1)
        total = packed.shape[0]
        size = max(1, total // cfg.minibatches)
        for _ in range(cfg.epochs):
            perm = torch.randperm(total, generator=generator, device=packed.device)
            for start in range(0, size * cfg.minibatches, size):
                cols = packed[perm[start:start + size]].split(list(widths.values()), 1)
                yield {k: c.reshape(-1, *data[k].shape[1:]) for k, c in zip(widths, cols)}

    MINIBATCH_KEYS = ("obs", "actions", "loss_mask", "log_prob", "mu", "advantages", "target_n", "old_value_n")
    STATS = ("loss/policy", "loss/value", "loss/entropy", "loss/bounds", "ppo/kl", "ppo/clip_fraction")

    def _stat_names(self) -> tuple[str, ...]:
        return self.STATS + ("ppo/grad_norm",) + (("cql/gap", "cql/alpha_prime", "cql/bound_fraction")
                                                  if self.cfg.cql else ())

    def losses(self, mb: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """(loss, STATS as one tensor, CQL gap or None) of a minibatch: tensor math only, no host
        reads, so `ppo.compile` can hand it to torch.compile whole (forward and backward)."""
        cfg, model = self.cfg, self.model
        mask = mb["loss_mask"]
        active = mask.sum(-1).clamp_min(1.0)
        mu, value_n = model.heads(mb["obs"])
        log_std = model.log_std.expand_as(mu)
        log_prob = gaussian_log_prob(mb["actions"], mu, log_std, mask, model.credit)  # (B, K)
        with torch.no_grad():
            kl = gaussian_kl(mb["mu"], mb["old_log_std"].expand_as(mu), mu, log_std, mask).mean()
        ratio = torch.exp(log_prob - mb["log_prob"])
        adv = mb["advantages"]
        surrogate = -torch.min(ratio * adv, ratio.clamp(1 - cfg.clip, 1 + cfg.clip) * adv).mean()
        target, old = mb["target_n"], mb["old_value_n"]
        v_loss = (value_n - target) ** 2
        if cfg.value_clip > 0:
            clipped = old + (value_n - old).clamp(-cfg.value_clip, cfg.value_clip)
            v_loss = torch.max(v_loss, (clipped - target) ** 2)
        v_loss = v_loss.mean()
        entropy = (gaussian_entropy(log_std, mask)).mean()
        b = cfg.soft_bound
        bounds = ((((mu - b).clamp_min(0) ** 2 + (mu + b).clamp_max(0) ** 2) * mask).sum(-1) / active).mean()
        actor_loss = surrogate - cfg.entropy_coef * entropy + cfg.bounds_coef * bounds
        loss = mb["actor_weight"] * actor_loss + cfg.value_coef * v_loss
        gap = None
        if cfg.cql and mb.get("offline_obs") is not None:
            gap = value_n.mean() - model.heads(mb["offline_obs"])[1].mean()  # E_ρ V − E_D V (normalized)
            # Only a violated constraint pushes V by default: nothing fits V on D's states, so the linear
            # Lagrangian α′·(gap − τ) has no minimum in V(D); with expert D it ran off
            # (docs/notebook/2026-12-17-and-before.md).
            excess = gap - cfg.cql_target
            loss = loss + self.log_alpha_prime.detach().exp() * (
                excess.clamp_min(0.0) if cfg.cql_penalty == "violation" else excess)
        clip_frac = ((ratio - 1).abs() > cfg.clip).float().mean()
        stats = torch.stack([surrogate, v_loss, entropy, bounds, kl, clip_frac]).detach()
        return loss, stats, gap

    def _dual_ascent(self, gap: torch.Tensor) -> None:
        """One Adam step on log α′ that raises α′ while the gap exceeds τ and lowers it below."""
        shared_gap = distributed.mean_scalar(gap).to(gap.dtype) if distributed.enabled() else gap
        self.alpha_opt.zero_grad(set_to_none=True)
        (-(self.log_alpha_prime.exp() * (shared_gap - self.cfg.cql_target))).backward()
        self.alpha_opt.step()

    def _frozen_params(self, frozen: list[list[int]]):
        """(actor parameters of the frozen arms, their log-std columns) or None; `frozen`: each
        locked arm's action columns. Only per-arm actors can be frozen whole (`ppo.actor_per_arm`;
        a shared actor serves every arm, so the config refuses a `locked: play` phase without them);
        the log-std columns are kept either way."""
        model = self.model
        if not frozen:
            return None
        locked = {tuple(sorted(c)) for c in frozen}
        params = [p for cols, actor in zip(model.groups or [], getattr(model, "actors", []))
                  if tuple(sorted(cols)) in locked for p in actor.parameters()]
        cols = torch.tensor(sorted(c for g in frozen for c in g), device=model.log_std.device)
        return params, cols

    def _step(self, mb: dict[str, torch.Tensor], adapt: bool = True) -> tuple[torch.Tensor, bool]:
        """One gradient step; (its stats row, whether the step was applied)."""
        cfg, model = self.cfg, self.model
        loss, stats, gap = self._losses(mb)
        if cfg.lr_schedule == "adaptive" and adapt:  # the minibatch's KL before this step sets this step's rate
            kl = stats[self.STATS.index("ppo/kl")]
            if distributed.enabled():  # every rank adapts the learning rate identically
                kl = distributed.mean_scalar(kl)
            self.lr = adapt_lr(self.lr, float(kl), cfg)
            for g in self.optimizer.param_groups:
                g["lr"] = self.lr
        extra = []  # the CQL columns: gap, α′, whether the constraint bound (NaN while D is empty)
        if cfg.cql:
            nan = torch.full((), math.nan)
            bound = nan if gap is None else (gap.detach() > cfg.cql_target).float()
            extra = [nan if gap is None else gap.detach(), self.log_alpha_prime.detach().exp(), bound]
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if gap is not None:  # after the backward: a compiled loss may read log α′ again there
            self._dual_ascent(gap.detach())
        distributed.average_gradients(model.parameters())
        grad_norm = nn.utils.clip_grad_norm_(model.parameters(), cfg.max_grad_norm, foreach=True)
        applied = bool(torch.isfinite(loss) & torch.isfinite(grad_norm))
        if applied:
            frozen = getattr(self, "_frozen", None)
            if frozen is not None:
                params, cols = frozen
                for p in params:
                    p.grad = None  # Adam skips them: no step, moments kept for when they learn again
                kept = model.log_std.detach()[cols].clone()
            self.optimizer.step()
            if frozen is not None:
                with torch.no_grad():
                    model.log_std[cols] = kept
        else:  # NaN never reaches the weights (nor Adam's moments): drop this minibatch's step
            self.skipped_steps += 1
            warnings.warn(f"PPO: non-finite loss or gradient, minibatch update skipped ({self.skipped_steps} so far)",
                          RuntimeWarning, stacklevel=2)
        return torch.cat([stats, grad_norm.detach().reshape(1), *[e.reshape(1) for e in extra]]), applied
