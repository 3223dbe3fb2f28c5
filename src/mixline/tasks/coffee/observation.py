"""The 74-entry observation of the reference implementation (index table: docs/observation.md)."""
from __future__ import annotations

import torch

OBS_DIM = 74

# name -> (start, stop) in the observation vector
OBS_LAYOUT = {
    "spoon_arm_q_scaled": (0, 9),
    "cup_arm_q_scaled": (9, 18),
    "spoon_arm_qd": (18, 27),  # 0.1 * joint velocity
    "spoon_to_spoon_gripper": (27, 30),  # spoon grasp point - spoon-arm grip point (world)
    "cup_arm_qd": (30, 39),
    "cup_to_cup_gripper": (39, 42),
    "spoon_pos": (42, 45),
    "spoon_quat": (45, 49),  # (w, x, y, z)
    "cup_pos": (49, 52),
    "cup_quat": (52, 56),
    "spoon_arm_q": (56, 65),  # raw joint positions
    "cup_arm_q": (65, 74),
}


def coffee_observation(q: torch.Tensor, qd: torch.Tensor, q_low: torch.Tensor, q_high: torch.Tensor,
                       rel: torch.Tensor, poses: torch.Tensor, clip: float) -> torch.Tensor:
    """q, qd: (N, 18) both arms (spoon arm first); rel: (N, 2, 3) grasp site minus grip site, spoon
    then cup; poses: (N, 14) position + quaternion of the spoon, then of the cup."""
    scaled = 2.0 * (q - q_low) / (q_high - q_low) - 1.0
    qd = 0.1 * qd
    obs = torch.cat([scaled, qd[:, :9], rel[:, 0], qd[:, 9:], rel[:, 1], poses, q], dim=1)
    return obs.clamp(-clip, clip).to(torch.float32)
