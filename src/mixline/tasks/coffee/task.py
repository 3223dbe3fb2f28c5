"""The bimanual coffee task on a batched backend: resets, action mapping, observation,
success predicates and failure terminations.

Implemented so far: the stage-1 (grasp_lift) success predicate and the failure terminations shared
by all stages. Stage rewards and the stage 2/3 predicates are not in yet: reward is 0.
"""
from __future__ import annotations

import math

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
        self.obs_sites = torch.tensor([[self.site["spoon_grasp"], self.site["cup_grasp"]],
                                       [self.site["spoon_arm/grip"], self.site["cup_arm/grip"]]], device=dev)
        self.object_qpos = torch.cat([i.spoon_qpos, i.cup_qpos]).to(dev)
        n = backend.num_envs
        self.success_streak = torch.zeros(n, dtype=torch.long, device=dev)
        self.time_seen = backend.time.clone()
        found = [i.sensors[f"contact/{a}{side}_{o}"].start for a, o in (("spoon_arm/", "spoon"), ("cup_arm/", "cup"))
                 for side in ("left", "right")]
        self.finger_found_col = torch.tensor(found, device=dev)  # (spoon L, spoon R, cup L, cup R)
        self.cup_quat_xy = i.cup_qpos[4:6].to(dev)
        self.object_z_adr = torch.stack([i.spoon_qpos[2], i.cup_qpos[2]]).to(dev)
        self.rest_z = torch.tensor([scene.SPOON_POS[2], scene.CUP_POS[2]], dtype=torch.float64, device=dev)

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
        self.after_reset(env_ids)

    def after_reset(self, env_ids: torch.Tensor) -> None:
        """Clear per-episode bookkeeping of envs whose physics state was just replaced."""
        self.success_streak[env_ids] = 0
        self.time_seen[env_ids] = self.backend.time[env_ids]

    # -- control ----------------------------------------------------------------------------
    def apply_actions(self, actions: torch.Tensor) -> None:
        self.targets = torch.clamp(self.targets + self.action_gain * actions.to(torch.float64),
                                   self.q_low, self.q_high)
        self.backend.ctrl[:] = self.targets

    # -- observation ------------------------------------------------------------------------
    def observe(self) -> torch.Tensor:
        b = self.backend
        # Object grasp sites minus gripper sites, spoon then cup, in one gather.
        rel = b.site_xpos[:, self.obs_sites[0]] - b.site_xpos[:, self.obs_sites[1]]
        poses = b.qpos[:, self.object_qpos]
        return coffee_observation(b.qpos[:, self.q_adr], b.qvel[:, self.qd_adr], self.q_low, self.q_high,
                                  rel[:, 0], rel[:, 1], poses[:, :7], poses[:, 7:], self.cfg.obs_clip)

    # -- success and failure ----------------------------------------------------------------
    def held(self) -> torch.Tensor:
        """(N, 2) bool: spoon held by both spoon-arm fingers, cup by both cup-arm fingers."""
        found = self.backend.sensordata[:, self.finger_found_col] > 0
        return found.view(-1, 2, 2).all(2)

    def object_heights(self) -> torch.Tensor:
        """(N, 2) height of spoon and cup above their rest height."""
        return self.backend.qpos[:, self.object_z_adr] - self.rest_z

    def cup_tilt_cos(self) -> torch.Tensor:
        """Cosine of the angle between the cup's axis and world up (from its quaternion)."""
        xy = self.backend.qpos[:, self.cup_quat_xy]
        return 1 - 2 * (xy * xy).sum(1)

    def failures(self) -> dict[str, torch.Tensor]:
        b, c = self.backend, self.cfg
        h = self.object_heights()
        finite = torch.isfinite(b.qpos.sum(1) + b.qvel.sum(1))  # NaN and inf survive the sums
        # MuJoCo resets a diverging world itself (with a warning): its clock jumps back to 0.
        return {
            "dropped": (h < -c.fall_margin).any(1),
            "cup_tipped": self.cup_tilt_cos() < math.cos(math.radians(c.cup_fail_tilt_deg)),
            "ejected": (h > c.max_object_height).any(1),
            "physics_fault": ~finite | (b.time < self.time_seen + 0.5 * c.control_dt),
        }

    def evaluate(self) -> StepResult:
        n, c = self.backend.num_envs, self.cfg
        fails = self.failures()
        self.time_seen.copy_(self.backend.time)
        failure = torch.stack(list(fails.values()), 1).any(1)
        lifted_and_held = (self.held() & (self.object_heights() >= c.lift_height)).all(1) & ~failure
        if c.stage == "grasp_lift":
            self.success_streak = torch.where(lifted_and_held, self.success_streak + 1, 0)
        success = self.success_streak >= c.success_hold_steps
        terminated = failure | (success & c.terminate_on_success)
        zeros = torch.zeros(n, dtype=torch.float32, device=self.device)
        extras = {"failure": failure, "grasp_lift_now": lifted_and_held,
                  **{f"failure/{k}": v for k, v in fails.items()}}
        return StepResult(reward=zeros, terminated=terminated, success=success, extras=extras)
