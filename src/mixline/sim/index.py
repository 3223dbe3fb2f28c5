"""Name -> index lookups into a compiled coffee model, resolved once so hot paths index tensors."""
from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
import torch

from mixline.sim import franka
from mixline.sim.scene import ARMS


@dataclass
class SceneIndex:
    arm_qpos: torch.Tensor  # (2, 9) qpos addresses, spoon arm then cup arm
    arm_dof: torch.Tensor  # (2, 9) dof addresses
    q_low: torch.Tensor  # (18,) joint lower limits, both arms
    q_high: torch.Tensor  # (18,)
    spoon_qpos: torch.Tensor  # (7,) free joint: pos, quat (w, x, y, z)
    cup_qpos: torch.Tensor  # (7,)
    spoon_dof0: torch.Tensor  # first dof address of the spoon's free joint (linear velocity xyz, then angular)
    cup_dof0: torch.Tensor
    sites: dict[str, int]
    sensors: dict[str, slice]  # contact sensors: 4 values each (found, force xyz)

    @classmethod
    def from_model(cls, m: mujoco.MjModel) -> SceneIndex:
        def jid(name):
            return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)

        joints = [[jid(n) for n in franka.arm_joint_names(p)] for p in ARMS]
        qadr = np.array([[m.jnt_qposadr[j] for j in arm] for arm in joints])
        dadr = np.array([[m.jnt_dofadr[j] for j in arm] for arm in joints])
        ranges = np.concatenate([m.jnt_range[arm] for arm in joints])
        sites = {m.site(i).name: i for i in range(m.nsite)}
        sensors = {}
        for i in range(m.nsensor):
            a, n = m.sensor_adr[i], m.sensor_dim[i]
            sensors[m.sensor(i).name] = slice(int(a), int(a + n))
        free = lambda name: m.jnt_qposadr[jid(name)] + np.arange(7)
        t = lambda x: torch.as_tensor(np.asarray(x))
        dof0 = lambda name: t(m.jnt_dofadr[jid(name)])  # noqa: E731
        return cls(t(qadr), t(dadr), t(ranges[:, 0]), t(ranges[:, 1]), t(free("spoon")), t(free("cup")),
                   dof0("spoon"), dof0("cup"), sites, sensors)
