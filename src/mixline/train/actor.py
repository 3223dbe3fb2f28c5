"""A trained policy acting on a batched env: the deterministic policy (Gaussian mean) on the env's
last observation, with the wait schedule's in-episode rule as trained (or forced on/off)."""
from __future__ import annotations

import torch

from mixline.algos.ppo import PPOConfig
from mixline.algos.wait import WaitConfig, WaitSchedule, current_subgoal
from mixline.train import checkpoint
from mixline.train.config import TrainConfig
from mixline.train.export import DeterministicPolicy, policy_dims


def load_model(ckpt: dict):
    """The ActorCritic of a training checkpoint (in eval mode)."""
    cfg = TrainConfig.from_dict(ckpt["config"])
    spec = ckpt["model_spec"]
    model = PPOConfig.build_model(cfg.ppo, spec["obs_dim"], spec["action_dim"], groups=spec.get("action_groups"))
    model.load_state_dict(ckpt["model"])
    return model.eval(), cfg


def load_policy(path) -> tuple[DeterministicPolicy, TrainConfig, dict]:
    ckpt = checkpoint.load(path, policy_ok=True)
    model, cfg = load_model(ckpt)
    return DeterministicPolicy(model).eval(), cfg, ckpt


class PolicyActor:
    """`noise_std` (A,) optional: Gaussian noise added to the deterministic action (clipped to
    [-1, 1]), drawn from `generator` — for collecting data around a policy's own trajectories."""

    def __init__(self, env, policy, wait: WaitSchedule | None = None, noise_std: torch.Tensor | None = None,
                 generator: torch.Generator | None = None):
        self.env, self.policy, self.wait = env, policy, wait
        self.noise_std, self.generator = noise_std, generator
        self.obs_dim = check_policy_fits(env, policy, env.name or "the env")

    def act(self) -> torch.Tensor:
        with torch.no_grad():
            a = self.policy(self.env.last_obs[:, :self.obs_dim])
            if self.noise_std is not None:
                eps = torch.randn(a.shape, generator=self.generator, device=a.device)
                a = (a + eps * self.noise_std).clamp(-1.0, 1.0)
        if self.wait is None:
            return a
        act_mask, _ = self.wait.masks(current_subgoal(self.env.last_info), self.env.num_envs)
        play = self.wait.play_mask()  # a locked arm that plays its policy, as in training
        return a * act_mask if play is None else a * act_mask + a * play


def wait_schedule(env, cfg, ckpt: dict, rule: str = "auto") -> WaitSchedule:
    """`auto`: the phase and rule the checkpoint was at; `on`/`off`: every arm acts, the in-episode
    rule forced on or off."""
    task = env.task
    if rule == "auto":
        wait = WaitSchedule(cfg.wait, task.action_groups, env.action_dim, task.passive_actions(), env.device)
        wait.load_state_dict({**ckpt["wait"], "recent": []})
        return wait
    if rule not in ("on", "off"):
        raise ValueError(f"wait rule must be auto, on or off, got {rule!r}")
    return WaitSchedule(WaitConfig(hold=rule == "on"), task.action_groups, env.action_dim, task.passive_actions(),
                        env.device)


def check_policy_fits(env, policy, name: str) -> int:
    """The observation entries the policy reads: all of the env's, or its task's base entries when
    the env appends extras after them (a stage policy on coffee/full with observe_stage)."""
    from mixline.config import ConfigError
    obs_dim, action_dim = policy_dims(policy)
    fits = obs_dim in (env.obs_dim, getattr(env.task, "base_obs_dim", env.obs_dim))
    if not fits or env.action_dim != action_dim:
        raise ConfigError(f"checkpoint policy maps {obs_dim} -> {action_dim}, "
                          f"{name} has obs {env.obs_dim}, actions {env.action_dim}")
    return obs_dim


class LoadedPolicy:
    """A trained policy of either kind with what evaluation needs: the task and env config it was
    trained for, how to build its wait schedule on an env, and provenance."""

    def __init__(self, path):
        from pathlib import Path

        p = Path(path)
        if p.is_dir() and (p / "policy_checkpoint.pt").is_file():  # a finished run: the policy it selected
            p = path = p / "policy_checkpoint.pt"
        raw = checkpoint.load_raw(p / "checkpoints" / "latest.pt" if p.is_dir() else p)
        self.offline = raw.get("format", "").startswith("mixline-offline")
        if self.offline:
            import json

            from mixline.train.offline import load_offline_policy
            self.policy, self.cfg, self.ckpt = load_offline_policy(path)
            meta = json.loads(self.ckpt["dataset_meta"])
            self.task, self.env = meta.get("task", "coffee/full"), dict(meta.get("env_config", {}))
            self.iteration, self.env_steps = int(self.ckpt["algo"]["steps"]), 0
        else:
            self.policy, self.cfg, self.ckpt = load_policy(path)
            self.task, self.env = self.cfg.task, dict(self.cfg.env)
            self.iteration, self.env_steps = self.ckpt["iteration"], self.ckpt["env_steps"]
        self.path = self.ckpt["path"]

    def wait(self, env, rule: str = "auto") -> WaitSchedule | None:
        """PPO policies: their wait schedule (see `wait_schedule`); offline policies have none."""
        if self.offline:
            return None if rule == "auto" else wait_schedule(env, None, None, rule)
        return wait_schedule(env, self.cfg, self.ckpt, rule)

    def actor(self, env, rule: str = "auto", noise_scale: float = 0.0,
              generator: torch.Generator | None = None) -> PolicyActor:
        """`noise_scale` k > 0 (PPO policies): act with the trained Gaussian's noise scaled by k
        (k = 1: the policy's own sampling as in training)."""
        noise = None
        if noise_scale > 0:
            if self.offline:
                raise ValueError(f"{self.path}: action noise needs a PPO policy's learned std")
            noise = (noise_scale * self.policy.model.std.detach()).to(env.device)
        actor = PolicyActor(env, self.policy.to(env.device), None, noise, generator)  # checks the fit first
        actor.wait = self.wait(env, rule)
        return actor
