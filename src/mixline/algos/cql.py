"""Conservative Q-learning on SAC (CQL(H), Kumar et al. 2020), CQL+BC, and behaviour cloning, for offline
datasets. Read top to bottom: networks, config, one update.

- Actor: tanh-squashed Gaussian, log-std clamped to [-5, 2], with the observation normalizer
  (dataset statistics) inside, so the exported policy takes raw observations.
- Critics: `num_critics` Q-networks (twin by default) as one batched ensemble, with Polyak-averaged
  targets; backup r + γ(1 - terminal)·min Q'(s', a') with no entropy term (CORL's default), a' ~ π(s')
  or, with `backup: mean`, π's deterministic action.
  Time-outs are not terminals.
- CQL(H), importance sampled: logsumexp over `num_actions` uniform random actions (minus their
  log-density), `num_actions` policy actions at s and at s' (minus log π), all evaluated at s in one
  ensemble call (optionally with samples around the data's action, `near_data_actions`), minus
  Q(s, a_data): the gap each critic is pushed down by, weighted by α′·min_q_weight. With the
  Lagrange form α′ is learned by dual ascent so that the gap settles at `target_gap`.
- SAC entropy temperature α learned toward target entropy −action_dim.
- `bc_steps`: the first updates train the actor to reproduce the dataset actions (warm start): the
  mean by squared error, the spread by the data's likelihood with the mean held fixed.
- After it the actor minimises (α·log π − min Q)/mean|Q| (`algo: cql`), plus `bc_weight` × the
  squared-error BC term with `algo: cql_bc` (TD3+BC's normalisation, so the weight does not depend
  on the reward scale): a policy with that term is reported as CQL+BC, not CQL.
- CQL-AWR (`algo: cql_awr`): the same conservative critics, with the actor extracted from them by
  advantage-weighted regression on the data's actions (AWAC/CRR's form): weights exp(β·(min Q'(s, a)
  − min Q'(s, π(s)))), clipped at `max_weight`, on the squared error of tanh(mean) to a and on the
  spread's likelihood of a (mean held fixed). The actor never leaves the data's actions; the critic
  chooses among them. No BC term: with all weights equal the loss would be BC's, so it is its own name.
- Behaviour cloning (`algo: bc`): the same actor, its deterministic action tanh(mean) fitted to the
  dataset actions by squared error (CORL's and d3rlpy's default BC).
- `update` returns detached 0-dim tensors: no host-device sync per update; the runner reads them
  once per log interval.
"""
from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from typing import Literal

import torch
from torch import nn

from mixline import distributed
from mixline.algos.networks import ACTIVATIONS, mlp
from mixline.algos.normalizer import RunningNorm
from mixline.config import require

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0
EDGE = 1 - 1e-6  # dataset actions at ±1 are pulled inside for atanh
SPREAD_EDGE = 1 - 1e-3  # for the warm start's spread fit: atanh(±1 ∓ 1e-3) = ±3.8, not ±7.3


class TanhGaussianActor(nn.Module):
    def __init__(self, obs_dim: int, action_dim: int, hidden: list[int], activation: str, obs_clip: float = 10.0):
        super().__init__()
        self.obs_dim, self.action_dim = obs_dim, action_dim
        self.obs_norm = RunningNorm(obs_dim, clip=obs_clip)
        self.net = mlp([obs_dim, *hidden], activation, 2 * action_dim)

    def _dist(self, obs, std_head_only: bool = False):
        """(mean, log-std) of raw observations; `std_head_only`: the log-std from the trunk's
        features detached, so a loss on it trains the log-std's output columns alone."""
        if not std_head_only:
            mu, log_std = self.net(self.obs_norm(obs)).chunk(2, -1)
            return mu, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)
        h, last, a = self.net[:-1](self.obs_norm(obs)), self.net[-1], self.action_dim
        mu = nn.functional.linear(h, last.weight[:a], last.bias[:a])
        log_std = nn.functional.linear(h.detach(), last.weight[a:], last.bias[a:])
        return mu, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """Deterministic action tanh(mean) of raw observations (what export ships)."""
        return torch.tanh(self._dist(obs)[0])

    def sample(self, obs: torch.Tensor, n: int | None = None, dist=None):
        """Actions (B[, n], A) and their log-probabilities (B[, n]) by the reparameterization trick;
        `dist`: (mean, log_std) of `obs` when already computed."""
        mu, log_std = dist if dist is not None else self._dist(obs)
        if n is not None:
            mu, log_std = mu.unsqueeze(1).expand(-1, n, -1), log_std.unsqueeze(1).expand(-1, n, -1)
        u = mu + log_std.exp() * torch.randn_like(mu)
        return torch.tanh(u), _squashed_log_prob(u, mu, log_std)

    def log_prob(self, obs: torch.Tensor, actions: torch.Tensor, edge: float = EDGE,
                 fixed_mean: bool = False, dist=None) -> torch.Tensor:
        """log π(actions | obs), actions pulled inside ±edge for atanh; `fixed_mean`: no gradient
        through the mean (the likelihood then fits the spread only); `dist` as in `sample`."""
        mu, log_std = dist if dist is not None else self._dist(obs)
        u = torch.atanh(actions.clamp(-edge, edge))
        return _squashed_log_prob(u, mu.detach() if fixed_mean else mu, log_std)


def _squashed_log_prob(u, mu, log_std):
    z = (u - mu) * torch.exp(-log_std)
    gauss = (-0.5 * z**2 - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
    # log |d tanh(u)/du| = log(1 - tanh²u), written stably
    return gauss - (2 * (math.log(2) - u - nn.functional.softplus(-2 * u))).sum(-1)


class EnsembleLinear(nn.Module):
    """`n` independent linear layers applied as one batched matmul: (n, M, in) -> (n, M, out)."""

    def __init__(self, n: int, d_in: int, d_out: int):
        super().__init__()
        bound = 1.0 / math.sqrt(d_in)  # nn.Linear's default init, per member
        self.weight = nn.Parameter(torch.empty(n, d_in, d_out).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(n, 1, d_out).uniform_(-bound, bound))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.baddbmm(self.bias, x, self.weight)


class QEnsemble(nn.Module):
    """`n` Q-networks on (normalized obs, action) as one batched MLP: every critic evaluates every
    (state, action) pair of a call in the same matmuls, with no Python loop over critics. The first
    layer is split into its observation and action columns (the same linear map on [obs, action]),
    so a state's observation part is computed once for all the actions sampled at it."""

    def __init__(self, obs_dim: int, action_dim: int, hidden: list[int], activation: str, obs_norm: RunningNorm,
                 n: int = 2):
        super().__init__()
        self.n = n
        self.obs_norm = obs_norm  # shared with the actor (dataset statistics, fixed)
        first = EnsembleLinear(n, obs_dim + action_dim, hidden[0])  # split below, initialized as one layer
        self.w_obs = nn.Parameter(first.weight.data[:, :obs_dim].clone())
        self.w_act = nn.Parameter(first.weight.data[:, obs_dim:].clone())
        self.b_first = first.bias
        self.act = ACTIVATIONS[activation]()
        layers: list[nn.Module] = []
        for a, b in zip(hidden[:-1], hidden[1:]):
            layers += [EnsembleLinear(n, a, b), ACTIVATIONS[activation]()]
        self.net = nn.Sequential(*layers, EnsembleLinear(n, hidden[-1], 1))

    def forward(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Q-values (n, B) of raw obs (B, O) and actions (B, A), or (n, B, K) of K sampled actions
        per state (B, K, A)."""
        x = self.obs_norm(obs).unsqueeze(0).expand(self.n, -1, -1)
        h_obs = torch.baddbmm(self.b_first, x, self.w_obs)  # (n, B, H)
        sampled = actions.dim() == obs.dim() + 1
        acts = actions.reshape(1, -1, actions.shape[-1]).expand(self.n, -1, -1)
        h_act = torch.bmm(acts, self.w_act)  # (n, B*K, H)
        if sampled:
            h = h_obs.unsqueeze(2) + h_act.view(self.n, *actions.shape[:-1], -1)  # (n, B, K, H)
        else:
            h = h_obs + h_act
        out = self.net(self.act(h).reshape(self.n, -1, h.shape[-1]))
        return out.view(self.n, *actions.shape[:-1])


def action_slope(critic: QEnsemble, obs: torch.Tensor, actions: torch.Tensor,
                 create_graph: bool = False) -> torch.Tensor:
    """Mean over states of |∇ₐ min_i Q_i(s, a)|² at these actions: the slope an actor ascending Q
    meets there (with `create_graph`, differentiable in the critics' parameters)."""
    with torch.enable_grad():
        a = actions.detach().requires_grad_(True)
        (grad,) = torch.autograd.grad(critic(obs, a).min(0).values.sum(), a, create_graph=create_graph)
    return (grad ** 2).sum(-1).mean()


def gradient_step(opt, loss: torch.Tensor, params, max_grad_norm: float = 0.0) -> None:
    """One optimizer step on `loss` (gradients averaged over torchrun ranks, optionally clipped)."""
    joint_step(loss, [(opt, params)], max_grad_norm)


def joint_step(loss: torch.Tensor, steps: list, max_grad_norm: float = 0.0) -> None:
    """One backward through `loss`, then each (optimizer, its parameters)'s step, each network
    clipped on its own: for losses of disjoint networks summed, the same steps as one
    `gradient_step` each, with one pass of the autograd engine."""
    steps = [(opt, list(params)) for opt, params in steps]
    for opt, _ in steps:
        opt.zero_grad(set_to_none=True)
    loss.backward()
    for opt, params in steps:
        distributed.average_gradients(params)  # torchrun: data-parallel over dataset shards
        if max_grad_norm > 0:
            nn.utils.clip_grad_norm_(params, max_grad_norm)
        opt.step()


def conservative_gap(q_sampled: torch.Tensor, log_density: torch.Tensor | None, q_data: torch.Tensor,
                     temperature: float) -> torch.Tensor:
    """CQL(H)'s importance-sampled regularizer per critic: mean over states of
    T·logsumexp_k((Q(s, a_k) - log p(a_k)) / T) - Q(s, a_data). q_sampled (E, B, K), log_density
    (B, K) of the proposal each a_k came from (None: no correction), q_data (E, B) -> (E,)."""
    q = q_sampled if log_density is None else q_sampled - log_density
    lse = torch.logsumexp(q / temperature, -1) * temperature
    return (lse - q_data).mean(-1)


def action_error(mu: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """Per sample, the squared error of the deterministic action tanh(mean) to the data's action,
    summed over action dims: BC's loss, and the term advantage-weighted extraction weighs (B,)."""
    return ((torch.tanh(mu) - actions) ** 2).sum(-1)


def advantage_weights(adv: torch.Tensor, cfg: "CQLConfig") -> torch.Tensor:
    """Advantage-weighted regression's weights exp(β·advantage), clipped at max_weight (IQL, CQL-AWR)."""
    return torch.exp(cfg.beta * adv).clamp(max=cfg.max_weight)


def weight_stats(prefix: str, adv: torch.Tensor, weight: torch.Tensor, max_weight: float) -> dict:
    """What advantage-weighted extraction logs per update (IQL's `iql/`, CQL-AWR's `awr/`)."""
    return {f"{prefix}/advantage_mean": adv.mean(), f"{prefix}/weight_mean": weight.mean(),
            f"{prefix}/weight_max": weight.max(), f"{prefix}/weight_clipped": (weight >= max_weight).float().mean()}


@dataclass(frozen=True)
class CQLConfig:
    # cql: CQL(H), no BC term after the warm start; cql_bc: CQL with `bc_weight` × the BC term in the
    # actor loss (reported as CQL+BC); cql_awr: CQL's critics, the actor by advantage-weighted
    # regression (CQL-AWR); bc: behaviour cloning; iql: mixline.algos.iql (keys below)
    algo: Literal["cql", "cql_bc", "cql_awr", "bc", "iql"] = "cql"
    hidden: tuple[int, ...] = (256, 128, 64)  # REFERENCE §2 (SAC)
    actor_hidden: tuple[int, ...] = ()  # the actor's own sizes; () = `hidden` (the critics keep `hidden`)
    num_critics: int = 2
    activation: Literal["elu", "relu", "tanh", "silu"] = "elu"
    batch_size: int = 1024
    gamma: float = 0.99
    tau: float = 0.005
    actor_lr: float = 3e-5
    critic_lr: float = 3e-4
    alpha_lr: float = 3e-4  # SAC's temperature rate; 0 holds α at init_alpha (no entropy tuning)
    init_alpha: float = 1.0
    num_actions: int = 10  # random and policy actions each, per state, for the CQL logsumexp
    temperature: float = 1.0
    # CQL(H)'s logsumexp over the sampled actions: importance sampled (each a_k's Q less its log
    # density under the proposal it came from), or over the raw Q values of the sampled actions and
    # the data's action (the CQL authors' and CORL's other branch). A policy fitted to near-deterministic
    # data has log-densities tens of nats above the uniform proposal's (~40 in the 12-dim test), so
    # importance sampling gives its samples almost no weight and the term pushes down only the random actions
    # (docs/notebook/2026-12-23.md)
    importance_sample: bool = True
    # a third proposal for that logsumexp: `near_data_actions` samples a_data + N(0, near_data_std²)
    # per state (clipped to the action box; importance sampled by the Gaussian's density, the clip
    # ignored): pushes Q down around each data action, against Q's maximum sitting off a narrow
    # dataset's actions. Screened on the chained data (8 samples, σ 0.1): the actor still left the
    # data, 47/256 (docs/notebook/2026-12-23.md). 0: CQL's own two proposals
    near_data_actions: int = 0
    near_data_std: float = 0.1
    # λ × |∇ₐ min_i Q_i(s, a)|² at the data's actions, added to the critics' loss: with one action
    # per state nothing in CQL(H) sets Q's slope at the data's action, and the actor climbed that
    # slope 0.06-0.16 RMS off the data in every screen (docs/notebook/2026-12-23.md). The penalty
    # makes the data's action a stationary point of the Q the actor ascends. A variant, reported as
    # CQL+GP, not CQL. Eager double backward (the critics' call for it is not compiled). 0: off
    action_gradient_penalty: float = 0.0
    min_q_weight: float = 1.0
    lagrange: bool = True
    target_gap: float = 5.0
    alpha_prime_lr: float = 3e-4
    bc_steps: int = 0  # actor warm start by behaviour cloning
    # the actor's rate during the warm start (0: actor_lr). A slow actor rate for CQL's own updates
    # (its authors' 3e-5) fits the warm start itself too loosely to pass the task
    # (docs/notebook/2026-12-23.md); this keeps BC's rate for the warm start
    bc_lr: float = 0.0
    # what the warm start's spread likelihood trains: "shared" (the whole actor, as the mean's fit
    # does) or "head" (the log-std's output columns only). Shared, the likelihood of near-deterministic
    # data pulls the trunk too: on recipe seed 2's chained data the warm start's actions stayed
    # 0.11-0.14 RMS from the data's where BC alone reaches 0.06 by 2k updates and 0.04 by 12k
    # (docs/notebook/2026-12-23.md)
    warm_start_spread: Literal["shared", "head"] = "shared"
    # the actor's Adam starts afresh when the warm start ends (kept, its second moments are the
    # converged BC loss's, below the Q loss's gradients, so its first CQL steps exceed the rate).
    # Screened on the chained data: the actor left the data in its first 1k CQL updates all the
    # same, 22/256, so the moments were not the cause (docs/notebook/2026-12-23.md)
    fresh_actor_optimizer: bool = False
    # cql_bc after the warm start: actor loss (α·log π − Q)/mean|Q| + bc_weight·bc_loss (TD3+BC's
    # form). Keeps the policy on the data's actions, where narrow data leave CQL's importance-sampled
    # term blind (docs/notebook/2026-12-17-and-before.md); algo cql has no such term
    bc_weight: float = 1.0
    # a' of the Bellman target: a sample of π(s') (CQL's), or π's deterministic action (see
    # docs/notebook/2026-12-17-and-before.md: on data from deterministic policies the CQL term pushes sampled
    # actions down and the sampled backup then drags Q down with them)
    backup: Literal["sample", "mean"] = "sample"
    reward_scale: float = 0.01  # as PPO's: coffee/full pays up to ~70 per step (stage offsets)
    # The last transition of a successful episode (a time-out: collection truncates at success):
    # "timeout" bootstraps from the value of the next state, a state the data never hold as a
    # current one; "absorbing" makes it terminal with the success state's value added exactly,
    # γ/(1 − γ) × the task's per-step reward after success (the full task: its last stage offset)
    success: Literal["timeout", "absorbing"] = "timeout"
    # the reward the critics learn: "task" (the dataset's, the env's dense shaped reward) or
    # "stages" (1 for each stage the transition completes, the success step terminal; nothing else:
    # sparse progress, the regime of AntMaze where IQL extracts the good behaviour from mixed data).
    # Why: on dataset (iii) the dense reward pays a failing stir nearly what success pays (the stage
    # offsets are built so success is worth no more than the best step before it), and IQL's
    # advantages ranked the failed episodes' stir actions above the successful ones' (AUC 0.26;
    # docs/notebook/2026-12-24.md). reward_scale applies to both
    reward: Literal["task", "stages"] = "task"
    max_grad_norm: float = 0.0  # 0 = no clipping
    # IQL (algo: iql): V's expectile, the advantage weights' inverse temperature and their clip
    # (β and the clip also CQL-AWR's).
    # The clip is 10 (CORL and d3rlpy: 100): on recipe seed 3's data a few critic errors took
    # weights to 100 and the batch's effective size to a fifth; clipped at 10 (with the cosine
    # actor rate) IQL went from 4% to 86% there (docs/notebook/2026-12-21.md, "IQL's actor rate")
    expectile: float = 0.7
    beta: float = 3.0
    max_weight: float = 10.0
    # IQL's policy extraction: advantage-weighted squared error of tanh(mean) to the data actions
    # ("mse", CORL's deterministic IQL: the weighted form of the BC loss), or their advantage-weighted
    # log-likelihood under a Gaussian around tanh(mean) ("log_prob"). On recipe seed 1's chained data
    # (24k updates, 256 whole-task episodes): mse 254/256, log_prob 51/256, BC 245/256
    # (docs/notebook/2026-12-18.md)
    awr_loss: Literal["log_prob", "mse"] = "mse"
    # the actor's learning rate over the run: "constant", or "cosine" from actor_lr to 0 at
    # run.updates (the IQL authors' schedule for the actor; the offline runner applies it); "auto":
    # cosine for iql and cql_awr (advantage-weighted extraction), constant for the others. On recipe
    # seeds 2 and 3's data IQL at a constant rate scored 16% and 4% (docs/notebook/2026-12-21.md,
    # "IQL's actor rate")
    actor_lr_schedule: Literal["auto", "constant", "cosine"] = "auto"
    # speed (results equal within floating-point tolerance: tests/test_offline.py)
    fused_optimizer: bool = False  # Adam's fused kernel for every network; false: PyTorch's per-parameter loop
    compile: bool = False  # torch.compile the networks' forward and backward inside `update` (~20 s once)

    def validate(self) -> None:
        require(self.num_critics >= 2, f"config key 'cql.num_critics' must be >= 2, got {self.num_critics}")
        require(self.near_data_actions >= 0 and self.near_data_std > 0,
                f"config keys 'cql.near_data_actions' must be >= 0 and 'cql.near_data_std' > 0, got "
                f"{self.near_data_actions}, {self.near_data_std}")
        for key in ("batch_size", "num_actions"):
            require(getattr(self, key) >= 1, f"config key 'cql.{key}' must be >= 1, got {getattr(self, key)}")
        require(self.alpha_lr >= 0, f"config key 'cql.alpha_lr' must be >= 0, got {self.alpha_lr}")
        for key in ("actor_lr", "critic_lr", "alpha_prime_lr", "init_alpha", "temperature", "reward_scale"):
            require(getattr(self, key) > 0, f"config key 'cql.{key}' must be > 0, got {getattr(self, key)}")
        require(0 < self.gamma <= 1, f"config key 'cql.gamma' must be in (0, 1], got {self.gamma}")
        require(0 < self.tau <= 1, f"config key 'cql.tau' must be in (0, 1], got {self.tau}")
        require(self.bc_steps >= 0, f"config key 'cql.bc_steps' must be >= 0, got {self.bc_steps}")
        require(self.bc_lr >= 0, f"config key 'cql.bc_lr' must be >= 0, got {self.bc_lr}")
        require(self.warm_start_spread in ("shared", "head"),
                f"config key 'cql.warm_start_spread' must be shared or head, got {self.warm_start_spread!r}")
        require(0 < self.expectile < 1, f"config key 'cql.expectile' must be in (0, 1), got {self.expectile}")
        require(self.beta >= 0 and self.max_weight > 0,
                f"config keys 'cql.beta' must be >= 0 and 'cql.max_weight' > 0, got {self.beta}, {self.max_weight}")
        require(self.success in ("timeout", "absorbing"),
                f"config key 'cql.success' must be timeout or absorbing, got {self.success!r}")
        require(self.reward in ("task", "stages"),
                f"config key 'cql.reward' must be task or stages, got {self.reward!r}")
        require(not (self.reward == "stages" and self.success == "absorbing"),
                "config keys 'cql.reward' stages and 'cql.success' absorbing exclude each other "
                "(stages makes the success step terminal with nothing after it)")
        require(self.awr_loss in ("log_prob", "mse"),
                f"config key 'cql.awr_loss' must be log_prob or mse, got {self.awr_loss!r}")
        require(self.actor_lr_schedule in ("auto", "constant", "cosine"),
                f"config key 'cql.actor_lr_schedule' must be auto, constant or cosine, got {self.actor_lr_schedule!r}")
        require(self.action_gradient_penalty >= 0,
                f"config key 'cql.action_gradient_penalty' must be >= 0, got {self.action_gradient_penalty}")
        require(self.bc_weight >= 0, f"config key 'cql.bc_weight' must be >= 0, got {self.bc_weight}")
        require(len(self.hidden) >= 1 and all(h >= 1 for h in self.hidden),
                f"config key 'cql.hidden' must be a non-empty list of positive sizes, got {self.hidden}")
        require(all(h >= 1 for h in self.actor_hidden),
                f"config key 'cql.actor_hidden' must be a list of positive sizes, got {self.actor_hidden}")

    @property
    def actor_schedule(self) -> str:
        """The actor's rate schedule, "auto" resolved."""
        if self.actor_lr_schedule == "auto":
            return "cosine" if self.algo in ("iql", "cql_awr") else "constant"
        return self.actor_lr_schedule

    @property
    def actor_layers(self) -> list[int]:
        return list(self.actor_hidden or self.hidden)


def adam(cfg: CQLConfig, params, lr: float) -> torch.optim.Adam:
    return torch.optim.Adam(params, lr=lr, fused=cfg.fused_optimizer or None)


def compiled(cfg: CQLConfig, fn):
    """`fn` (a module or a method) as `update` calls it: torch.compile'd with `cql.compile`. The
    modules themselves stay eager (export, diagnostics and state dicts see them unchanged)."""
    return torch.compile(fn, dynamic=False) if cfg.compile else fn


def build_actor(cfg: CQLConfig, obs_dim: int, action_dim: int, device="cpu"):
    """(actor, its Adam) of an offline learner, on `device`."""
    actor = TanhGaussianActor(obs_dim, action_dim, cfg.actor_layers, cfg.activation).to(device)
    return actor, adam(cfg, actor.parameters(), cfg.actor_lr)


def build_critics(cfg: CQLConfig, obs_dim: int, action_dim: int, obs_norm: RunningNorm):
    """(Q ensemble, its frozen Polyak target, its Adam), all on the actor's normalizer (and its device)."""
    critic = QEnsemble(obs_dim, action_dim, list(cfg.hidden), cfg.activation, obs_norm,
                       cfg.num_critics).to(obs_norm.mean.device)
    target = copy.deepcopy(critic).requires_grad_(False)
    target.obs_norm = obs_norm  # one normalizer for all networks
    return critic, target, adam(cfg, critic.parameters(), cfg.critic_lr)


class CQL:
    """Networks, optimizers and the update. `update(batch)` takes a dict of (B, ...) tensors:
    observations, actions, rewards, next_observations, terminals."""

    def __init__(self, cfg: CQLConfig, obs_dim: int, action_dim: int, device="cpu"):
        self.cfg, self.action_dim = cfg, action_dim
        self.actor, self.actor_opt = build_actor(cfg, obs_dim, action_dim, device)
        self._dist = compiled(cfg, self.actor._dist)
        self.steps = 0
        if cfg.algo == "bc":
            return
        self.critic, self.critic_target, self.critic_opt = build_critics(cfg, obs_dim, action_dim, self.actor.obs_norm)
        self._q, self._q_target = compiled(cfg, self.critic), compiled(cfg, self.critic_target)
        self.log_alpha = torch.tensor(math.log(cfg.init_alpha), device=device, requires_grad=True)
        self.alpha_opt = adam(cfg, [self.log_alpha], cfg.alpha_lr)
        self.log_alpha_prime = torch.zeros((), device=device, requires_grad=True)
        self.alpha_prime_opt = adam(cfg, [self.log_alpha_prime], cfg.alpha_prime_lr)

    # -- state ------------------------------------------------------------------------------
    def modules(self) -> dict:
        out = {"actor": self.actor, "actor_opt": self.actor_opt}
        if self.cfg.algo != "bc":
            out.update({"critic": self.critic, "critic_target": self.critic_target, "critic_opt": self.critic_opt,
                        "alpha_opt": self.alpha_opt, "alpha_prime_opt": self.alpha_prime_opt})
        return out

    def state_dict(self) -> dict:
        d = {k: m.state_dict() for k, m in self.modules().items()}
        d["steps"] = self.steps
        if self.cfg.algo != "bc":
            d["log_alpha"], d["log_alpha_prime"] = (self.log_alpha.detach().clone(),
                                                    self.log_alpha_prime.detach().clone())
        return d

    def load_state_dict(self, d: dict) -> None:
        for k, m in self.modules().items():
            m.load_state_dict(d[k])
        self.steps = int(d["steps"])
        if self.cfg.algo != "bc":
            with torch.no_grad():
                self.log_alpha.copy_(d["log_alpha"])
                self.log_alpha_prime.copy_(d["log_alpha_prime"])

    # -- update -----------------------------------------------------------------------------
    def bc_loss(self, obs: torch.Tensor, actions: torch.Tensor, dist=None) -> torch.Tensor:
        """Deterministic behaviour cloning: squared error of tanh(mean) to the dataset actions, per
        action dim. (The squashed log-likelihood is dominated by actions at the ±1 limits, whose
        pre-tanh values atanh(±1 ∓ ε) are outliers: it fits them and nothing else.)"""
        mu = dist[0] if dist is not None else self._dist(obs)[0]
        return action_error(mu, actions).mean()

    def spread_loss(self, obs: torch.Tensor, actions: torch.Tensor, dist=None) -> torch.Tensor:
        """Negative log-likelihood of the dataset actions with the mean held fixed: fits only the
        policy's spread to the data's (the warm start's std; the entropy bonus alone would widen it
        without bound, and a' ~ π(s') in the Bellman target would become random actions)."""
        return -self.actor.log_prob(obs, actions, edge=SPREAD_EDGE, fixed_mean=True, dist=dist).mean()

    @torch.no_grad()
    def advantages(self, obs: torch.Tensor, actions: torch.Tensor, dist=None) -> torch.Tensor:
        """CQL-AWR's advantage of the data's actions over the policy's deterministic action (the one
        the `mean` backup uses), by the target critics: min Q'(s, a) − min Q'(s, tanh(mean(s)))."""
        mu = (dist if dist is not None else self._dist(obs))[0]
        both = torch.stack([actions, torch.tanh(mu)], 1)  # (B, 2, A): one ensemble call
        q = self._q_target(obs, both).min(0).values
        return q[:, 0] - q[:, 1]

    def parameters(self) -> list[torch.Tensor]:
        """Every learned tensor (networks, target networks, temperatures): what ranks must agree on."""
        mods = [self.actor] + ([self.critic, self.critic_target] if self.cfg.algo != "bc" else [])
        ps = [t for m in mods for t in list(m.parameters()) + list(m.buffers())]
        return ps + ([self.log_alpha, self.log_alpha_prime] if self.cfg.algo != "bc" else [])

    def _step(self, opt, loss, params) -> None:
        gradient_step(opt, loss, params, self.cfg.max_grad_norm)

    def update(self, b: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        self.steps += 1
        if self.cfg.algo == "bc":
            loss = self.bc_loss(b["observations"], b["actions"])
            self._step(self.actor_opt, loss, self.actor.parameters())
            return {"loss/actor": loss.detach()}
        cfg = self.cfg
        obs, act, nxt = b["observations"], b["actions"], b["next_observations"]
        reward = b["rewards"] * cfg.reward_scale
        alpha = self.log_alpha.exp().detach()
        n, bsz = cfg.num_actions, obs.shape[0]

        # actor and temperature: one actor pass at s serves the sample and the BC terms
        warm = self.steps <= cfg.bc_steps
        if cfg.fresh_actor_optimizer and cfg.bc_steps and self.steps == cfg.bc_steps + 1:
            self.actor_opt.state.clear()  # Adam's moments and step count restart with the new objective
        # with warm_start_spread head a spread likelihood (the warm start's, CQL-AWR's) trains the
        # log-std's columns only: the trunk's features reach them detached
        head = cfg.warm_start_spread == "head" and (warm or cfg.algo == "cql_awr")
        dist = self._dist(obs, std_head_only=True) if head else self._dist(obs)
        pi, logp = self.actor.sample(obs, dist=dist)
        if warm:
            actor_loss = self.bc_loss(obs, act, dist) + self.spread_loss(obs, act, dist)
        elif cfg.algo == "cql_awr":
            adv = self.advantages(obs, act, dist)
            weight = advantage_weights(adv, cfg)
            fit = action_error(dist[0], act)
            spread = -self.actor.log_prob(obs, act, edge=SPREAD_EDGE, fixed_mean=True, dist=dist)
            actor_loss = (weight * (fit + spread)).mean()
        else:
            q_pi = self._q(obs, pi).min(0).values
            actor_loss = (alpha * logp - q_pi).mean() / q_pi.abs().mean().detach().clamp_min(1e-3)
            if cfg.algo == "cql_bc":
                actor_loss = actor_loss + cfg.bc_weight * self.bc_loss(obs, act, dist)
        self._step(self.actor_opt, actor_loss, self.actor.parameters())
        # the warm start has no entropy term: α waits for it; CQL-AWR's actor loss has none at all
        if self.steps > cfg.bc_steps and cfg.alpha_lr > 0 and cfg.algo != "cql_awr":
            alpha_loss = -(self.log_alpha * (logp.detach() - self.action_dim)).mean()  # target entropy -A
            self._step(self.alpha_opt, alpha_loss, [self.log_alpha])

        # critics: Bellman error; a sampled backup a' comes from the same pass at s' as the CQL actions
        with torch.no_grad():
            a_cur, logp_cur = self.actor.sample(obs, n, dist=self._dist(obs))  # the actor after its step
            sampled = cfg.backup == "sample"
            dist_nxt = self._dist(nxt)
            a_nxt, logp_nxt = self.actor.sample(nxt, n + sampled, dist=dist_nxt)
            if sampled:
                a2, a_nxt, logp_nxt = a_nxt[:, 0], a_nxt[:, 1:], logp_nxt[:, 1:]
            else:
                a2 = torch.tanh(dist_nxt[0])  # π's deterministic action
            q_next = self._q_target(nxt, a2).min(0).values
            target = reward + cfg.gamma * (1.0 - b["terminals"].float()) * q_next
        q_data = self._q(obs, act)  # (E, B)
        bellman = 0.5 * ((q_data - target) ** 2).mean(1).sum()

        # CQL(H) gap, importance sampled: all 3n sampled actions of every state in one call
        rand = torch.rand((bsz, n, self.action_dim), device=obs.device) * 2 - 1
        uniform_logp = torch.full((bsz, n), self.action_dim * math.log(0.5), device=obs.device)
        samples, log_density = [rand, a_nxt, a_cur], [uniform_logp, logp_nxt, logp_cur]
        if cfg.near_data_actions:
            noise = torch.randn((bsz, cfg.near_data_actions, self.action_dim), device=obs.device) * cfg.near_data_std
            samples.append((act.unsqueeze(1) + noise).clamp(-1.0, 1.0))
            log_density.append((-0.5 * (noise / cfg.near_data_std) ** 2).sum(-1)
                               - self.action_dim * (math.log(cfg.near_data_std) + 0.5 * math.log(2 * math.pi)))
        q_sampled = self._q(obs, torch.cat(samples, 1))  # (E, B, 3n [+ near_data_actions])
        if cfg.importance_sample:
            gap = conservative_gap(q_sampled, torch.cat(log_density, 1), q_data, cfg.temperature)
        else:
            q_all = torch.cat([q_sampled, q_data.unsqueeze(-1)], -1)  # (E, B, 3n + 1)
            gap = conservative_gap(q_all, None, q_data, cfg.temperature)
        if cfg.lagrange:
            alpha_prime = self.log_alpha_prime.exp().clamp(0.0, 1e6)
            cql = (alpha_prime.detach() * cfg.min_q_weight * (gap - cfg.target_gap)).sum()
            ap_loss = -(alpha_prime * cfg.min_q_weight * (gap.detach() - cfg.target_gap)).mean()
            self._step(self.alpha_prime_opt, ap_loss, [self.log_alpha_prime])
        else:
            alpha_prime = torch.ones((), device=obs.device)
            cql = cfg.min_q_weight * gap.sum()
        critic_loss = bellman + cql
        if cfg.action_gradient_penalty:
            slope = action_slope(self.critic, obs, act, create_graph=True)
            critic_loss = critic_loss + cfg.action_gradient_penalty * slope
        self._step(self.critic_opt, critic_loss, self.critic.parameters())

        # targets
        with torch.no_grad():
            torch._foreach_lerp_(list(self.critic_target.parameters()), list(self.critic.parameters()), cfg.tau)
        stats = {"loss/actor": actor_loss, "loss/bellman": bellman, "loss/cql": cql, "cql/gap": gap.mean(),
                 "cql/alpha_prime": alpha_prime, "sac/alpha": alpha, "q/data_mean": q_data[0].mean(),
                 "q/target_mean": target.mean(), "sac/entropy": -logp.mean()}
        if cfg.action_gradient_penalty:
            stats["cql/action_slope"] = slope
        if cfg.algo == "cql_awr" and not warm:
            stats.update(weight_stats("awr", adv, weight, cfg.max_weight))
        return {k: v.detach() for k, v in stats.items()}


def make_offline_algo(cfg: CQLConfig, obs_dim: int, action_dim: int, device="cpu"):
    """The learner `cfg.algo` names: CQL (or its BC mode) or IQL, all with the same interface, on `device`."""
    if cfg.algo == "iql":
        from mixline.algos.iql import IQL
        return IQL(cfg, obs_dim, action_dim, device)
    return CQL(cfg, obs_dim, action_dim, device)
