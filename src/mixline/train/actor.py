"""A trained policy acting on a batched env: the deterministic policy (Gaussian mean) on the env's
last observation, with the wait schedule's in-episode rule as trained (or forced on/off)."""
from __future__ import annotations

import torch

from mixline.algos.wait import WaitConfig, WaitSchedule, current_subgoal


class PolicyActor:
    def __init__(self, env, policy, wait: WaitSchedule | None = None):
        self.env, self.policy, self.wait = env, policy, wait

    def act(self) -> torch.Tensor:
        with torch.no_grad():
            a = self.policy(self.env.last_obs)
        if self.wait is None:
            return a
        act_mask, _ = self.wait.masks(current_subgoal(self.env.last_info), self.env.num_envs)
        return a * act_mask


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


def check_policy_fits(env, policy, name: str) -> None:
    from mixline.config import ConfigError
    if env.obs_dim != policy.model.obs_dim or env.action_dim != policy.model.action_dim:
        raise ConfigError(f"checkpoint policy maps {policy.model.obs_dim} -> {policy.model.action_dim}, "
                          f"{name} has obs {env.obs_dim}, actions {env.action_dim}")
