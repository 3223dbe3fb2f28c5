"""The bimanual coffee task on a batched backend: resets, action mapping, observation.

Stage rewards, terminations and success predicates are composed from `terms` per stage; a stage
with no terms yields zero reward and ends only on its time limit.
"""
from __future__ import annotations

import numpy as np
import torch

from mixline.sim import scene
from mixline.sim.index import SceneIndex
from mixline.tasks.base import StepResult, Task
from mixline.tasks.coffee.config import CoffeeConfig
from mixline.tasks.coffee.observation import OBS_DIM, coffee_observation

ACTION_DIM = 18


class CoffeeTask(Task):
    obs_dim = OBS_DIM
    action_dim = ACTION_DIM

    def __init__(self, cfg: CoffeeConfig, backend):
        self.cfg = cfg
        self.backend = backend
        self.episode_length = cfg.episode_length
        m = backend.model
        self.idx = SceneIndex.from_model(m)
        dev = backend.device
        self.device = dev
        i = self.idx
        self.q_adr = i.arm_qpos.reshape(-1).to(dev)
        self.qd_adr = i.arm_dof.reshape(-1).to(dev)
        self.q_low = i.q_low.to(dev)
        self.q_high = i.q_high.to(dev)
        speed = torch.tensor([cfg.arm_speed_scale] * 7 + [cfg.finger_speed_scale] * 2, dtype=torch.float64)
        self.action_gain = (speed.repeat(2) * cfg.control_dt * cfg.action_scale).to(dev)
        self.home_q = torch.tensor(scene.SPOON_ARM_HOME + scene.CUP_ARM_HOME, dtype=torch.float64, device=dev)
        # Default full qpos (arms at home, objects at rest) from the model's reference pose.
        q0 = torch.as_tensor(np.array(m.qpos0), device=dev).clone()
        q0[self.q_adr] = self.home_q
        self.default_qpos = q0
        self.targets = self.home_q.repeat(backend.num_envs, 1)
        self.revolute = torch.tensor(([1.0] * 7 + [0.0] * 2) * 2, dtype=torch.float64, device=dev)
        self.site = {name: k for name, k in i.sites.items()}

    # -- resets -----------------------------------------------------------------------------
    def reset(self, env_ids: torch.Tensor, generator: torch.Generator) -> None:
        n = len(env_ids)
        if n == 0:
            return
        noise = (torch.rand((n, ACTION_DIM), generator=generator, dtype=torch.float64, device=self.device)
                 * 2 - 1) * self.cfg.joint_noise * self.revolute  # fingers start open
        arm_q = torch.clamp(self.home_q + noise, self.q_low, self.q_high)
        qpos = self.default_qpos.repeat(n, 1)
        qpos[:, self.q_adr] = arm_q
        qvel = torch.zeros((n, self.backend.model.nv), dtype=torch.float64, device=self.device)
        self.targets[env_ids] = arm_q
        self.backend.reset_to(env_ids, qpos.cpu().numpy(), qvel.cpu().numpy(), arm_q.cpu().numpy())

    # -- control ----------------------------------------------------------------------------
    def apply_actions(self, actions: torch.Tensor) -> None:
        self.targets = torch.clamp(self.targets + self.action_gain * actions.to(torch.float64),
                                   self.q_low, self.q_high)
        self.backend.ctrl[:] = self.targets

    # -- observation ------------------------------------------------------------------------
    def site_pos(self, name: str) -> torch.Tensor:
        return self.backend.site_xpos[:, self.site[name]]

    def observe(self) -> torch.Tensor:
        b, i = self.backend, self.idx
        q = b.qpos[:, self.q_adr]
        qd = b.qvel[:, self.qd_adr]
        spoon_rel = self.site_pos("spoon_grasp") - self.site_pos("spoon_arm/grip")
        cup_rel = self.site_pos("cup_grasp") - self.site_pos("cup_arm/grip")
        return coffee_observation(q, qd, self.q_low, self.q_high, spoon_rel, cup_rel,
                                  b.qpos[:, i.spoon_qpos], b.qpos[:, i.cup_qpos], self.cfg.obs_clip)

    def evaluate(self) -> StepResult:
        n = self.backend.num_envs
        zeros = torch.zeros(n, dtype=torch.float32, device=self.device)
        false = torch.zeros(n, dtype=torch.bool, device=self.device)
        return StepResult(reward=zeros, terminated=false, success=false.clone())
