"""Grasp geometry for the coffee scene: the gripper frame each object is taken with, and IK joint
waypoints (pre-grasp, grasp, lifted) for an arm. Used by tests now and by the scripted expert."""
from __future__ import annotations

import numpy as np
import torch

from mixline.control.ik import solve_ik
from mixline.sim import scene
from mixline.sim.franka import Q_MAX, Q_MIN
from mixline.tasks.coffee.frames import grasp_frame

ARM_OF = {"spoon": 0, "cup": 1}
BASES = (np.array(scene.SPOON_BASE), np.array(scene.CUP_BASE))
HOMES = (np.array(scene.SPOON_ARM_HOME), np.array(scene.CUP_ARM_HOME))


def arm_ik(arm: int, q_start: np.ndarray, tcp_pos: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """7 arm joints putting the TCP at world position `tcp_pos` with orientation `rot`."""
    q, err = solve_ik(torch.tensor(np.array([q_start[:7]])), torch.tensor(np.array([tcp_pos - BASES[arm]])),
                      torch.tensor(np.array([rot])), torch.tensor(Q_MIN), torch.tensor(Q_MAX))
    if err.item() > 1e-5:
        raise RuntimeError(f"IK did not converge for arm {arm} (error {err.item():.2e})")
    return q[0].numpy()


def grasp_waypoints(obj: str, grasp_pos: np.ndarray, lift: float = 0.15, approach: float = 0.08):
    """Joint waypoints (pre, at, up) for taking `obj` whose grasp site is at `grasp_pos`."""
    arm = ARM_OF[obj]
    rot = grasp_frame(obj)
    pre = arm_ik(arm, HOMES[arm], grasp_pos - approach * rot[:, 2], rot)
    at = arm_ik(arm, pre, grasp_pos, rot)
    up = arm_ik(arm, at, grasp_pos + np.array([0.0, 0.0, lift]), rot)
    return pre, at, up
