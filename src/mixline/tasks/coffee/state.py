"""`CoffeeState`: the batched quantities reward terms and predicates are written against.

Built once per control step from the backend buffers (no per-env loops); every field has leading
dimension N. Arm index 0 = spoon arm, 1 = cup arm; object index 0 = spoon, 1 = cup.
"""
from __future__ import annotations

from typing import NamedTuple

import torch

from mixline.sim import franka, scene

ARM_PREFIX = scene.ARMS
OBJECTS = ("spoon", "cup")


class StateBuffers(NamedTuple):
    """The backend buffers a `CoffeeState` reads (by default the backend itself, which has them as
    attributes): passed explicitly into the compiled step, so that they are its inputs."""
    qpos: torch.Tensor
    qvel: torch.Tensor
    site_xpos: torch.Tensor
    site_xmat: torch.Tensor
    sensordata: torch.Tensor
    time: torch.Tensor


class cached_property:  # noqa: N801 (named after functools')
    """functools.cached_property without its per-access lock (Python < 3.12 takes an RLock on
    every first access; a state is read by one thread, and ~30 fields a step add up)."""

    def __init__(self, fn):
        self.fn = fn
        self.__doc__ = fn.__doc__

    def __set_name__(self, owner, name):
        self.name = name

    def __get__(self, obj, cls=None):
        if obj is None:
            return self
        value = obj.__dict__[self.name] = self.fn(obj)  # later reads find the instance attribute
        return value


class CoffeeState:
    """Lazily read: each field is computed on first access and cached for this step, so a stage
    pays only for the quantities its terms use. Fields (leading dimension N):

    q, qd (N, 18): arm joints, spoon arm first (7 revolute + 2 fingers each); q_low, q_high (18,);
    actions (N, 18) this step's clipped actions; grip_pos (N, 2, 3) TCP of each arm; grip_rot
    (N, 2, 3, 3) TCP frame (columns x, y = finger axis, z = approach); pad_pos (N, 2, 2, 3) inner
    face centre of [arm][left, right] pad; grasp_pos (N, 2, 3) grasp sites of spoon, cup; obj_pos,
    obj_quat (w, x, y, z), obj_rot (spoon x = long axis to the tip, cup z = up), obj_lin_vel;
    grip_distance (N, 2) TCP to grasp site;
    obj_height (N, 2) above the rest height; spoon_tip, cup_rim (N, 3); finger_contact (N, 2, 2)
    bool and finger_force (N, 2, 2) newtons per [arm][left, right] finger with its own object;
    arm_table_force, arm_other_object_force (N, 2); arm_arm_force, spoon_cup_force (N,);
    arm_clearance (N,) metres between the arms' wrist capsules (negative: interpenetrating).
    """

    def __init__(self, reader: StateReader, actions: torch.Tensor, buffers: StateBuffers | None = None):
        self._r = reader
        self.buffers = buffers or reader.backend  # the backend's (N, ...) state buffers
        self.actions = actions
        self.q_low, self.q_high = reader.q_low, reader.q_high

    # One gather per backend buffer (positions, velocities, sites, frames, contact sensors); the
    # fields are views into it.
    _qpos = cached_property(lambda s: s.buffers.qpos[:, s._r.qpos_idx])  # (N, 18 + 14): arms, objects
    _qvel = cached_property(lambda s: s.buffers.qvel[:, s._r.qvel_idx])  # (N, 18 + 6): arms, objects
    _site_pos = cached_property(lambda s: s.buffers.site_xpos[:, s._r.site_ids])  # (N, 10, 3)
    _frame = cached_property(lambda s: s.buffers.site_xmat[:, s._r.frame_ids].view(-1, 4, 3, 3))
    _sensor = cached_property(lambda s: s.buffers.sensordata[:, s._r.sensor_idx])  # (N, 10, 4): found, force
    _force = cached_property(lambda s: torch.linalg.vector_norm(s._sensor[..., 1:], dim=-1))

    q = cached_property(lambda s: s._qpos[:, :18])
    qd = cached_property(lambda s: s._qvel[:, :18])
    grip_pos = cached_property(lambda s: s._site_pos[:, 0:2])
    grip_rot = cached_property(lambda s: s._frame[:, 0:2])
    pad_pos = cached_property(lambda s: s._site_pos[:, 2:6].unflatten(1, (2, 2)))
    grasp_pos = cached_property(lambda s: s._site_pos[:, 6:8])
    # (N, 2) arm i's TCP to object i's grasp site: reach terms and the in-hand test share it
    grip_distance = cached_property(lambda s: torch.linalg.vector_norm(s.grip_pos - s.grasp_pos, dim=-1))
    obj_pose = cached_property(lambda s: s._qpos[:, 18:])  # (N, 14): spoon pos + quat, cup pos + quat
    _obj = cached_property(lambda s: s.obj_pose.view(-1, 2, 7))
    obj_pos = cached_property(lambda s: s._obj[..., :3])
    obj_quat = cached_property(lambda s: s._obj[..., 3:])
    obj_rot = cached_property(lambda s: s._frame[:, 2:4])  # grasp sites carry their body's frame
    obj_lin_vel = cached_property(lambda s: s._qvel[:, 18:].view(-1, 2, 3))
    obj_height = cached_property(lambda s: s._obj[..., 2] - s._r.rest_z)
    spoon_tip = cached_property(lambda s: s._site_pos[:, 8])
    cup_rim = cached_property(lambda s: s._site_pos[:, 9])
    finger_contact = cached_property(lambda s: s._sensor[:, 0:4, 0].unflatten(1, (2, 2)) > 0)
    finger_force = cached_property(lambda s: s._force[:, 0:4].unflatten(1, (2, 2)))
    arm_table_force = cached_property(lambda s: s._force[:, 4:6])
    arm_other_object_force = cached_property(lambda s: s._force[:, 6:8])
    arm_arm_force = cached_property(lambda s: s._force[:, 8])
    spoon_cup_force = cached_property(lambda s: s._force[:, 9])

    @cached_property
    def arm_clearance(self) -> torch.Tensor:
        """(N,) least surface distance between a clearance capsule of one arm (links 4-7, hand) and
        one of the other: how far the arms are from touching."""
        ends = self.buffers.site_xpos[:, self._r.clearance_sites]  # (N, 2 arms, K, 2 ends, 3)
        a, b = ends[:, 0, :, None], ends[:, 1, None, :]  # (N, K, 1, 2, 3) against (N, 1, K, 2, 3)
        gap = segment_distance(a[..., 0, :], a[..., 1, :], b[..., 0, :], b[..., 1, :])
        radii = self._r.clearance_radii.to(gap.dtype)
        return (gap - radii[0][:, None] - radii[1][None, :]).flatten(1).min(1).values

    @cached_property
    def held(self) -> torch.Tensor:
        """(N, 2) bool: each object touched by both fingers of its own gripper."""
        return self.finger_contact.all(2)

    @cached_property
    def cup_up(self) -> torch.Tensor:
        return self.obj_rot[:, 1, :, 2]

    @cached_property
    def tip_local(self) -> torch.Tensor:
        """(N, 3) spoon tip in the cup's frame (origin at the centre of its base, z = cup axis)."""
        rot = self.obj_rot[:, 1]
        return (rot.transpose(1, 2) @ (self.spoon_tip - self.obj_pos[:, 1]).unsqueeze(-1)).squeeze(-1)

    @cached_property
    def spoon_axis(self) -> torch.Tensor:
        return self.obj_rot[:, 0, :, 0]

    def replace(self, **fields) -> CoffeeState:
        """A copy with some fields overridden (constructed test states); derived fields recompute."""
        new = CoffeeState(self._r, self.actions, self.buffers)
        new._overrides = {**getattr(self, "_overrides", {}), **fields}
        new.__dict__.update(new._overrides)
        return new


def segment_distance(p0: torch.Tensor, p1: torch.Tensor, q0: torch.Tensor, q1: torch.Tensor) -> torch.Tensor:
    """Distance between segments p0-p1 and q0-q1 (batched over leading dimensions, last = xyz; no
    segment of zero length): the closest points' parameters s, t in [0, 1] in closed form, the
    parallel case (denominator 0) taking s = 0."""
    d1, d2, r = p1 - p0, q1 - q0, p0 - q0
    a, e = (d1 * d1).sum(-1), (d2 * d2).sum(-1)
    b, c, f = (d1 * d2).sum(-1), (d1 * r).sum(-1), (d2 * r).sum(-1)
    denom = a * e - b * b
    s = torch.where(denom > 1e-12 * a * e, ((b * f - c * e) / denom.clamp(min=1e-30)).clamp(0, 1), 0.0)
    t = (b * s + f) / e
    # t outside [0, 1]: clamp it and recompute s for it
    s = torch.where(t < 0, (-c / a).clamp(0, 1), torch.where(t > 1, ((b - c) / a).clamp(0, 1), s))
    t = t.clamp(0, 1)
    return torch.linalg.vector_norm(p0 + d1 * s[..., None] - q0 - d2 * t[..., None], dim=-1)


class StateReader:
    """Resolves the indices once, then reads a `CoffeeState` from a backend every step."""

    def __init__(self, idx, backend, q_adr, qd_adr, q_low, q_high, rest_z):
        dev = backend.device
        s = idx.sites
        t = lambda x: torch.tensor(x, device=dev)
        self.backend = backend
        self.q_adr, self.qd_adr, self.q_low, self.q_high, self.rest_z = q_adr, qd_adr, q_low, q_high, rest_z
        grip = [s[f"{a}grip"] for a in ARM_PREFIX]
        pads = [s[f"{a}pad_{side}"] for a in ARM_PREFIX for side in ("left", "right")]
        grasp = [s[f"{o}_grasp"] for o in OBJECTS]
        # site rows of CoffeeState._site_pos: grip (2), pads (2 x 2), grasp (2), spoon tip, cup rim
        self.site_ids = t(grip + pads + grasp + [s["spoon_tip"], s["cup_rim"]])
        self.frame_ids = t(grip + grasp)  # CoffeeState._frame: grip (2), grasp (2)
        caps = [franka.clearance_capsules(a) for a in ARM_PREFIX]  # per arm: (end site, end site, radius)
        self.clearance_sites = t([[[s[e0], s[e1]] for e0, e1, _ in arm] for arm in caps])  # (2, K, 2)
        self.clearance_radii = t([[r for _, _, r in arm] for arm in caps])  # (2, K)
        # qpos columns of CoffeeState._qpos: the arms' joints, then both free joints (2 x 7)
        obj_qpos = torch.stack([idx.spoon_qpos, idx.cup_qpos]).to(dev)
        self.qpos_idx = torch.cat([q_adr, obj_qpos.reshape(-1)])
        # qvel columns of CoffeeState._qvel: the arms' dofs, then the linear-velocity dofs of both
        # free joints (2 x 3)
        obj_dof = torch.stack([idx.spoon_dof0, idx.cup_dof0]).to(dev)[:, None] + torch.arange(3, device=dev)
        self.qvel_idx = torch.cat([qd_adr, obj_dof.reshape(-1)])
        force = lambda name: idx.sensors[f"contact/{name}"].start
        fingers = [force(f"{a}{side}_{o}") for a, o in zip(ARM_PREFIX, OBJECTS) for side in ("left", "right")]
        # sensor rows of CoffeeState._sensor: fingers (2 x 2), arm-table (2), arm-other object (2),
        # arm-arm, spoon-cup; each sensor's layout is (found, fx, fy, fz)
        starts = t(fingers + [force(f"{a}table") for a in ARM_PREFIX]
                   + [force(f"{ARM_PREFIX[0]}cup"), force(f"{ARM_PREFIX[1]}spoon"), force("arm_arm"),
                      force("spoon_cup")])
        self.sensor_idx = starts.unsqueeze(-1) + torch.arange(4, device=dev)

    def read(self, actions: torch.Tensor, buffers: StateBuffers | None = None) -> CoffeeState:
        return CoffeeState(self, actions, buffers)
