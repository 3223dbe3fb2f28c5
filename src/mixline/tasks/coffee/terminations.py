"""Failure terminations of the coffee tasks, Isaac-Lab style: each a small function of the task and
the step's `CoffeeState` returning (N,) bool, declared once in `FAILURES` (name, function, the config
keys it reads). Any failure ends the episode as a termination (no bootstrap). Time-outs are not
failures: the env truncates an episode at `episode_length` (bootstrapped), and a success ends it as
the task config says (`terminate_on_success` / `truncate_on_success`)."""
from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import torch

from mixline.tasks.coffee import success
from mixline.tasks.coffee.state import CoffeeState


def dropped(task, st: CoffeeState) -> torch.Tensor:
    """An object below its rest height by fall_margin; in insert/stir (and the full task once stage 1
    is done) also an object out of hand for more than drop_grace_steps."""
    c = task.cfg
    out = (st.obj_height < -c.fall_margin).any(1)
    if c.stage != "grasp_lift":
        # Once the objects should be in hand, letting go for a moment is a drop too.
        must_hold = task.progress.stage_reached >= 1 if c.stage == "full" else True
        task.unheld = torch.where(must_hold & ~task.in_hand(st).all(1), task.unheld + 1, 0)
        out |= task.unheld > c.drop_grace_steps
    return out


def cup_tipped(task, st: CoffeeState) -> torch.Tensor:
    return ~success.cup_upright(st, task.cfg.cup_fail_tilt_deg)


def ejected(task, st: CoffeeState) -> torch.Tensor:
    return (st.obj_height > task.cfg.max_object_height).any(1)


def unsafe_pose(task, st: CoffeeState) -> torch.Tensor:
    """Elbow (joint 4 of either arm) within elbow_singularity_margin of straight, or a fingertip
    centre point below the table top."""
    elbow = st.q.view(-1, 2, 9)[:, :, 3] > task.elbow_limit
    return elbow.any(1) | (st.grip_pos[..., 2] < 0.0).any(1)


def physics_fault(task, st: CoffeeState) -> torch.Tensor:
    """NaN/inf in the state (they survive the sums), or a clock that jumped back: MuJoCo resets a
    diverging world itself, with a warning."""
    b = st.buffers
    return ~torch.isfinite(b.qpos.sum(1) + b.qvel.sum(1)) | (b.time < task.time_seen + 0.5 * task.cfg.control_dt)


class DoneTerm(NamedTuple):
    name: str
    fn: Callable
    params: tuple[str, ...] = ()


FAILURES: tuple[DoneTerm, ...] = (
    DoneTerm("dropped", dropped, ("fall_margin", "stage", "drop_grace_steps", "hold_radius")),
    DoneTerm("cup_tipped", cup_tipped, ("cup_fail_tilt_deg",)),
    DoneTerm("ejected", ejected, ("max_object_height",)),
    DoneTerm("unsafe_pose", unsafe_pose, ("elbow_singularity_margin",)),
    DoneTerm("physics_fault", physics_fault, ("control_dt",)),
)
# the failures the reward's `fall` penalty pays for (the others are not the policy's doing alone)
FALL_FAILURES = ("dropped", "cup_tipped", "ejected")
