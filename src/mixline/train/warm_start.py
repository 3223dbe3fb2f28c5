"""Warm start: behaviour cloning of the scripted expert before PPO (`warm_start` config section).

The expert acts on home starts (or the stage's start bank) of the task, with Gaussian noise added to
the actions it sends (DART, Laskey et al. 2017: the demonstrations then cover the states a slightly
wrong policy drifts into) while the clean expert action is the label. The actor means are fitted to
the labels by mean squared error; the log-std and the critic are left as built. PPO then starts
from a policy that already grasps most of the time instead of having to find the grasp from
random motion: from scratch, stage 1 on the joint-limited Panda had 0 held-out successes in its
first 2.7M env steps (docs/notebook/2026-12-18.md).
"""
from __future__ import annotations

import time

import torch

from mixline.train.config import WarmStartConfig

DEMO_SEED_OFFSET = 200_003  # the demonstrations' env seed: run.seed + this (held-out: + 100_003)


class _Recorder:
    """Acts with the expert plus noise; keeps (observation, clean expert action) pairs and, per
    pair, which episode of which env it belongs to and whether that episode succeeded."""

    def __init__(self, env, expert, noise: float, generator: torch.Generator):
        self.env, self.expert, self.noise, self.generator = env, expert, noise, generator
        self.obs: list[torch.Tensor] = []
        self.actions: list[torch.Tensor] = []
        self.episode_of: list[torch.Tensor] = []  # (N,) each env's running episode index, per step
        self.episode = torch.zeros(env.num_envs, dtype=torch.long)
        self.succeeded: set[tuple[int, int]] = set()  # (env, episode) pairs that ended in success

    def act(self) -> torch.Tensor:
        a = self.expert.act()
        self.obs.append(self.env.last_obs.clone())
        self.actions.append(a.clone())
        self.episode_of.append(self.episode.clone())
        if not self.noise:
            return a
        eps = torch.randn(a.shape, generator=self.generator, device=a.device)
        return (a + self.noise * eps).clamp(-1.0, 1.0)

    def on_step(self, step: int) -> None:
        info = self.env.last_info
        if step == 0 or info is None or "episode" not in info:
            return
        ep = info["episode"]
        for i, ok in zip(ep["env_ids"].tolist(), ep["success"].tolist()):
            if ok:
                self.succeeded.add((i, int(self.episode[i])))
        self.episode[ep["env_ids"].cpu()] += 1

    def successful(self) -> torch.Tensor:
        """(steps × N,) bool: the pairs from episodes that ended in success."""
        ids = torch.arange(self.env.num_envs)
        return torch.cat([torch.tensor([(int(i), int(e)) in self.succeeded for i, e in zip(ids, eps)])
                          for eps in self.episode_of])


def collect_demonstrations(env, cfg: WarmStartConfig, seed: int) -> tuple[torch.Tensor, torch.Tensor, dict]:
    """(observations, expert actions, stats) from `cfg.episodes` noisy expert episodes on `env`
    (with `cfg.successes_only`, only the pairs of the episodes that succeeded)."""
    from mixline.control.expert import CoffeeExpert
    from mixline.evaluation import run_episodes

    rec = _Recorder(env, CoffeeExpert(env), cfg.noise, torch.Generator(device=env.device).manual_seed(seed))
    t0 = time.perf_counter()
    run = run_episodes(env, rec, cfg.episodes, on_step=rec.on_step)
    obs, actions = torch.cat(rec.obs), torch.cat(rec.actions)
    if cfg.successes_only:
        keep = rec.successful().to(obs.device)
        obs, actions = obs[keep], actions[keep]
    stats = {"episodes": run.episodes, "expert_success": sum(run.success) / max(1, run.episodes),
             "samples": int(obs.shape[0]), "successes_only": cfg.successes_only,
             "collect_s": round(time.perf_counter() - t0, 1)}
    return obs, actions, stats


def fit_actor(model, obs: torch.Tensor, actions: torch.Tensor, cfg: WarmStartConfig, seed: int) -> dict:
    """Fits the actor means of `model` (an ActorCritic) to `actions` by MSE; updates its observation
    normalizer with `obs` first. Critic and log-std keep their initial values."""
    model.obs_norm.update(obs)
    params = [p for name, p in model.named_parameters()
              if name != "log_std" and not name.startswith(("critic.", "v."))]  # the actor's
    opt = torch.optim.Adam(params, lr=cfg.lr)
    g = torch.Generator(device=obs.device).manual_seed(seed)
    t0 = time.perf_counter()
    losses = []
    for _ in range(cfg.epochs):
        perm = torch.randperm(len(obs), generator=g, device=obs.device)
        total = torch.zeros((), device=obs.device)
        for i in range(0, len(obs), cfg.batch):
            idx = perm[i:i + cfg.batch]
            loss = (model(obs[idx]) - actions[idx]).square().mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            total += loss.detach() * len(idx)
        losses.append(float(total) / len(obs))
    return {"epochs": cfg.epochs, "mse_first": round(losses[0], 6), "mse_last": round(losses[-1], 6),
            "fit_s": round(time.perf_counter() - t0, 1)}


def demo_env_config(task: str, env_cfg: dict) -> dict:
    """The training env's config for the demonstrations: as the held-out evaluation's (the task's
    own starts, no training aids, episodes ending at success), but stages 2 and 3 start from the
    training bank."""
    from mixline.train.heldout import heldout_env_config
    return heldout_env_config(task, env_cfg, env_cfg.get("state_bank", ""))


def clone_expert(model, task: str, env_cfg: dict, cfg: WarmStartConfig, seed: int, device="cpu",
                 log=None) -> tuple[dict, torch.Tensor]:
    """The warm start of `model` for `task`: demonstrations on an env of `demo_env_config` seeded
    with `seed`, then the actor fit. Returns what was done (recorded in the run's summary) and the
    demonstrations' observations (CQL+PPO's D with `ppo.cql_dataset: demonstrations`)."""
    from mixline.envs.registry import make_env
    if not task.startswith("coffee/"):
        from mixline.config import ConfigError
        raise ConfigError(f"warm_start.episodes > 0 needs a task with a scripted expert (coffee/*), not {task}")
    t0 = time.perf_counter()
    env = make_env(task, num_envs=cfg.num_envs, seed=seed, device=device, **demo_env_config(task, env_cfg))
    try:
        obs, actions, stats = collect_demonstrations(env, cfg, seed + 1)
    finally:
        env.close()
    stats.update(fit_actor(model, obs, actions, cfg, seed + 2))
    stats.update({"noise": cfg.noise, "seed": seed, "wall_s": round(time.perf_counter() - t0, 1)})
    if log:
        log(f"warm start: {stats['samples']} expert samples from {stats['episodes']} episodes (noise {cfg.noise}, "
            f"expert success {stats['expert_success']:.3f}); actor MSE {stats['mse_first']:.4f} -> "
            f"{stats['mse_last']:.4f} in {stats['fit_s']} s")
    return stats, obs
