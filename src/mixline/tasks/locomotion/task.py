"""Ant-v5 and Humanoid-v5 as batched tasks: the model files that ship inside `gymnasium`, and
Gymnasium's v5 observation, reward, termination and reset definitions (defaults as in
gymnasium.envs.mujoco.ant_v5 / humanoid_v5), computed for all worlds at once in torch.

Differences from Gymnasium, by design: actions are in [-1, 1] and mapped linearly onto the
actuators' ctrlrange (Humanoid: ±0.4), so every task speaks the same action range; observations
are float32; the time limit (1000 steps) is the env's truncation. The backend steps `frame_skip`
physics steps and then runs mj_rnePostConstraint, as Gymnasium does, so positions, COM quantities
and contact forces have Gymnasium's timing. tests/test_locomotion.py checks observations, rewards
and terminations against `gymnasium.make("Ant-v5" / "Humanoid-v5")` from identical states.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import mujoco
import numpy as np
import torch

from mixline.config import require
from mixline.tasks.base import StepResult, Task

ROBOT_DEFAULTS = {
    "ant": dict(forward_reward_weight=1.0, ctrl_cost_weight=0.5, contact_cost_weight=5e-4, healthy_reward=1.0,
                healthy_z_min=0.2, healthy_z_max=1.0, contact_force_clip=1.0, contact_cost_max=float("inf"),
                reset_noise_scale=0.1),
    "humanoid": dict(forward_reward_weight=1.25, ctrl_cost_weight=0.1, contact_cost_weight=5e-7, healthy_reward=5.0,
                     healthy_z_min=1.0, healthy_z_max=2.0, contact_force_clip=float("inf"), contact_cost_max=10.0,
                     reset_noise_scale=1e-2),
}
EXTRA_FIELDS = {"ant": ("xpos", "cfrc_ext"), "humanoid": ("xipos", "cinert", "cvel", "qfrc_actuator", "cfrc_ext")}


@dataclass(frozen=True)
class LocomotionConfig:
    robot: Literal["ant", "humanoid"] = "ant"
    episode_length: int = 1000
    frame_skip: int = 5
    forward_reward_weight: float = 1.0
    ctrl_cost_weight: float = 0.5
    contact_cost_weight: float = 5e-4
    healthy_reward: float = 1.0
    healthy_z_min: float = 0.2
    healthy_z_max: float = 1.0
    contact_force_clip: float = 1.0  # Ant: cfrc_ext clipped to ±this in the observation and the cost
    contact_cost_max: float = float("inf")  # Humanoid: the contact cost is capped at 10
    reset_noise_scale: float = 0.1
    terminate_when_unhealthy: bool = True
    num_threads: int = 0

    def validate(self) -> None:
        require(self.episode_length > 0, f"config key 'episode_length' must be > 0, got {self.episode_length}")
        require(self.frame_skip > 0, f"config key 'frame_skip' must be > 0, got {self.frame_skip}")
        require(self.healthy_z_min < self.healthy_z_max, "config keys 'healthy_z_min' < 'healthy_z_max' must hold")
        require(self.reset_noise_scale >= 0, "config key 'reset_noise_scale' must be >= 0")
        require(self.num_threads >= 0, f"config key 'num_threads' must be >= 0, got {self.num_threads}")


def build_model(robot: str) -> mujoco.MjModel:
    import gymnasium
    path = Path(gymnasium.__file__).parent / "envs" / "mujoco" / "assets" / f"{robot}.xml"
    return mujoco.MjModel.from_xml_path(str(path))


class LocomotionTask(Task):
    action_groups: dict = {}

    def __init__(self, cfg: LocomotionConfig, backend):
        self.cfg, self.backend = cfg, backend
        m = backend.model
        self.device = backend.device
        self.action_dim, self.episode_length = m.nu, cfg.episode_length
        self.dt = m.opt.timestep * cfg.frame_skip
        lo, hi = (torch.as_tensor(m.actuator_ctrlrange[:, k], dtype=torch.float64) for k in (0, 1))
        self.ctrl_mid, self.ctrl_half = (lo + hi) / 2, (hi - lo) / 2
        self.init_qpos = torch.as_tensor(m.qpos0.copy(), dtype=torch.float64)
        self.body_mass = torch.as_tensor(m.body_mass.copy(), dtype=torch.float64)
        self.ant = cfg.robot == "ant"
        self.xy_before = self._xy()
        self.obs_dim = self.observe().shape[1]

    def _xy(self) -> torch.Tensor:
        """(N, 2) the position whose velocity is paid: the torso (Ant) or the centre of mass (Humanoid)."""
        b = self.backend
        if self.ant:
            return b.xpos[:, 1, :2].clone()
        return (self.body_mass[None, :, None] * b.xipos).sum(1)[:, :2] / self.body_mass.sum()

    def _contact_forces(self) -> torch.Tensor:
        c = self.cfg.contact_force_clip
        return self.backend.cfrc_ext.clamp(-c, c)

    def reset(self, env_ids: torch.Tensor, generator: torch.Generator) -> None:
        n, m, s = len(env_ids), self.backend.model, self.cfg.reset_noise_scale
        if n == 0:
            return
        u = lambda k: (torch.rand((n, k), generator=generator, dtype=torch.float64) * 2 - 1) * s
        qpos = self.init_qpos + u(m.nq)
        qvel = (s * torch.randn((n, m.nv), generator=generator, dtype=torch.float64)) if self.ant else u(m.nv)
        self.backend.reset_to(env_ids, qpos.numpy(), qvel.numpy(), np.zeros((n, m.nu)))
        self.xy_before[env_ids] = self._xy()[env_ids]

    def apply_actions(self, actions: torch.Tensor) -> None:
        self.xy_before = self._xy()
        self.backend.ctrl[:] = self.ctrl_mid + self.ctrl_half * actions.to(torch.float64)

    def observe(self) -> torch.Tensor:
        b = self.backend
        parts = [b.qpos[:, 2:], b.qvel]
        if self.ant:
            parts.append(self._contact_forces()[:, 1:].flatten(1))
        else:
            parts += [b.cinert[:, 1:].flatten(1), b.cvel[:, 1:].flatten(1), b.qfrc_actuator[:, 6:],
                      b.cfrc_ext[:, 1:].flatten(1)]
        return torch.cat(parts, 1).float()

    def evaluate(self) -> StepResult:
        b, c = self.backend, self.cfg
        x_velocity = (self._xy()[:, 0] - self.xy_before[:, 0]) / self.dt
        z = b.qpos[:, 2]
        if self.ant:
            finite = torch.isfinite(b.qpos).all(1) & torch.isfinite(b.qvel).all(1)
            healthy = finite & (z >= c.healthy_z_min) & (z <= c.healthy_z_max)
        else:
            healthy = (z > c.healthy_z_min) & (z < c.healthy_z_max)
        contact = (c.contact_cost_weight * (self._contact_forces() ** 2).sum((1, 2))).clamp(max=c.contact_cost_max)
        terms = {"forward": c.forward_reward_weight * x_velocity, "healthy": c.healthy_reward * healthy.double(),
                 "ctrl": -c.ctrl_cost_weight * (b.ctrl**2).sum(1), "contact": -contact}
        reward = torch.stack(list(terms.values())).sum(0).float()
        terminated = ~healthy if c.terminate_when_unhealthy else torch.zeros_like(healthy)
        return StepResult(reward=reward, terminated=terminated, success=torch.zeros_like(healthy), terms=terms,
                          extras={"x_velocity": x_velocity})
