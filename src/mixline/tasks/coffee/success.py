"""Success predicates of the coffee stages, on `CoffeeState` (pure, batched), and the per-env
progress tracker that turns instantaneous conditions into stage success.

- grasp_lift: each object touched by both fingers of its gripper, its grasp site within
  `hold_radius` of the gripper's TCP (a grasp where it is meant to be, not a pinch at its edge), and
  lifted `lift_height` above its rest height, for `success_hold_steps` consecutive steps.
- insert: the spoon tip inside the cup (radially within the inner wall, between the bottom and
  `insert_depth` below the rim) with both objects held, the cup upright (tilt < `upright_deg`) and
  the arms `insert_clearance` apart, for `success_hold_steps` consecutive steps.
- stir: while inside the cup, held and upright, the tip's angle about the cup axis has swept
  `stir_turns` full turns (signed, so back-and-forth does not count); spoon-cup contact above
  `stir_max_force` or leaving the cup resets the count.
- full: the three in order in one episode (`stage_reached` counts them).
"""
from __future__ import annotations

import math

import torch

from mixline.sim import scene
from mixline.tasks.coffee.state import CoffeeState


def arm_lifted_and_held(s: CoffeeState, lift_height: float, hold_radius: float) -> torch.Tensor:
    """(N, 2): each object held by both fingers of its gripper with its grasp site within hold_radius
    of the TCP, and lifted lift_height. (Recipe seed 3's stage-1 policy held the cup by both fingers
    3 cm from its grasp site in a fifth of its successes, and the insert policy lost it there within
    its first steps: docs/notebook/2026-12-18.md.)"""
    return s.held & (s.grip_distance < hold_radius) & (s.obj_height >= lift_height)


def lifted_and_held(s: CoffeeState, lift_height: float, hold_radius: float) -> torch.Tensor:
    return arm_lifted_and_held(s, lift_height, hold_radius).all(1)


def cup_upright(s: CoffeeState, max_tilt_deg: float) -> torch.Tensor:
    return s.cup_up[:, 2] > math.cos(math.radians(max_tilt_deg))


def tip_in_cup_frame(s: CoffeeState) -> torch.Tensor:
    """(N, 3) spoon tip in the cup's frame (origin at the centre of the cup's base, z = cup axis)."""
    return s.tip_local


def tip_inside_cup(s: CoffeeState, depth: float, wall_margin: float = 0.0) -> torch.Tensor:
    p = tip_in_cup_frame(s)
    radial = torch.linalg.vector_norm(p[:, :2], dim=1)
    return ((radial < scene.CUP_INNER_R - wall_margin) & (p[:, 2] > 2 * scene.CUP_BOTTOM_HALF)
            & (p[:, 2] < scene.CUP_HEIGHT - depth))


def inserted(s: CoffeeState, depth: float, upright_deg: float) -> torch.Tensor:
    return tip_inside_cup(s, depth) & s.held.all(1) & cup_upright(s, upright_deg)


def arms_clear(s: CoffeeState, clearance: float) -> torch.Tensor:
    return s.arm_clearance >= clearance


def tip_angle(s: CoffeeState) -> torch.Tensor:
    p = tip_in_cup_frame(s)
    return torch.atan2(p[:, 1], p[:, 0])


def wrap_angle(a: torch.Tensor) -> torch.Tensor:
    return torch.remainder(a + math.pi, 2 * math.pi) - math.pi


class Progress:
    """Per-env counters behind the success flags; `reset(ids)` at every episode start."""

    def __init__(self, n: int, device):
        z = lambda dt=torch.long: torch.zeros(n, dtype=dt, device=device)
        self.streak = z()  # consecutive steps the current stage's condition held
        self.stage_reached = z()  # stages completed, in order (0..3)
        self.stir_angle = z(torch.float64)  # signed angle swept inside the cup, rad
        self.prev_angle = z(torch.float64)
        self.was_stirring = z(torch.bool)

    def reset(self, ids) -> None:
        for t in (self.streak, self.stage_reached, self.stir_angle, self.prev_angle, self.was_stirring):
            t[ids] = 0

    def hold(self, cond: torch.Tensor, steps: int) -> torch.Tensor:
        """Count consecutive steps of `cond`; true once the count reaches `steps`."""
        self.streak = torch.where(cond, self.streak + 1, 0)
        return self.streak >= steps

    def stir(self, s: CoffeeState, stirring: torch.Tensor) -> torch.Tensor:
        """Accumulate the tip's swept angle while `stirring`; returns |swept angle| in turns."""
        ang = tip_angle(s)
        delta = wrap_angle(ang - self.prev_angle)
        keep = stirring & self.was_stirring
        self.stir_angle = torch.where(keep, self.stir_angle + delta, 0.0)
        self.prev_angle, self.was_stirring = ang, stirring
        return self.stir_angle.abs() / (2 * math.pi)
