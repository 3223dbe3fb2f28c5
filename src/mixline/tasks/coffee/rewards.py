"""Reward and penalty terms of the coffee stages, Isaac-Lab style.

Every term is a small pure function `term(st, cfg, ctx)` of a `CoffeeState`, returning an
*unweighted* value, (N, 2) for terms of each arm (spoon arm, cup arm) and (N,) for terms of the
scene. Each term is declared once, one line in the per-stage tables of `reward_table.py`: its
function, default weight (the env config key `w_<name>` overrides it), value range and the config
keys it reads. Penalties return non-negative magnitudes and carry negative
weights. `ctx` holds what is
not physics state: "fall" (N,) bool (the task's failure flags) and "stir_delta" (N,) (the change of
|swept angle| this step, rad; 0 when not stirring) from `Progress.stir`. Table of terms:
docs/tasks.md.

The tables that declare each term's weight, range and config keys, and the reward they make, are in
`reward_table.py`.
"""
from __future__ import annotations

import math

import numpy as np
import torch

from mixline.sim import scene
from mixline.sim.franka import FINGER_MAX
from mixline.tasks.coffee import success
from mixline.tasks.coffee.frames import grasp_frame
from mixline.tasks.coffee.state import CoffeeState

AROUND_MARGIN = 0.002  # pads may sit this far inside the object's surface (contact penetration)
PAD_HALF_X, PAD_HALF_Z = 0.009, 0.012  # pad face half-size across and along the approach (franka.py)
NEAR = 0.02  # the finger term's full scale applies within this TCP-to-grasp-site distance
FAR_SCALE = 0.1  # ... and a tenth of it outside (the reference jumps ×100; see docs/tasks.md)
# m/s: tangential tip speed counted by stir_progress; ~1.5x the expert's stir (1 cm circle, 2 s per
# turn). At 0.3, PPO stirred ever faster (8 cm/s) and broke the stir on pushes and lost finger
# contact (docs/notebook/2026-12-17-and-before.md); faster than this pays nothing more.
STIR_SPEED_CLIP = 0.05
CUP_SPEED_CLIP = 1.0  # m/s
FORCE_EXCESS_CLIP = 5.0  # multiples of stir_max_force

_HX, _HY, _HZ = scene.SPOON_HANDLE_HALF
_CONSTANTS = {  # built once per device (creating tensors from Python lists costs more than the math)
    "grasp_frames": np.stack([grasp_frame("spoon"), grasp_frame("cup")]), "cup_base": scene.CUP_BASE,
    # half-extents of each object along the (across, closing, along) axes of `_pads_in_object`
    "half": [[_HX + PAD_HALF_X, _HY, _HZ + PAD_HALF_Z], [scene.CUP_OUTER_R, scene.CUP_OUTER_R, 0.5 * scene.CUP_HEIGHT]],
    # finger(): pad gap from wide open to closed on the object, per object
    "finger_travel": [2 * FINGER_MAX - 2 * _HY, 2 * FINGER_MAX - 2 * scene.CUP_OUTER_R],
    # distance(): the 2 cm doubling applies to the spoon arm only
    "inner_radius": [0.02, -1.0],
}
_DEVICE_CONSTANTS: dict = {}


def _const(name: str, like: torch.Tensor) -> torch.Tensor:
    key = (name, like.device, like.dtype)
    if key not in _DEVICE_CONSTANTS:
        _DEVICE_CONSTANTS[key] = torch.as_tensor(_CONSTANTS[name], dtype=like.dtype, device=like.device)
    return _DEVICE_CONSTANTS[key]


def prepare_constants(device: torch.device, dtype: torch.dtype = torch.float64) -> None:
    """Fills the constants cache for (device, dtype) up front: a compiled graph that filled it
    while tracing would fail its guard on the dict at the next call and compile a second time."""
    like = torch.empty(0, dtype=dtype, device=device)
    for name in _CONSTANTS:
        _const(name, like)


def _once(st: CoffeeState, key: str, fn):
    """`fn(st)` computed once per state: several terms share the pad geometry."""
    cache = st.__dict__.setdefault("_reward_cache", {})
    if key not in cache:
        cache[key] = fn(st)
    return cache[key]


def _unit(v: torch.Tensor) -> torch.Tensor:
    return v / torch.linalg.vector_norm(v, dim=-1, keepdim=True).clamp_min(1e-9)


# -- stage 1: grasp and lift -------------------------------------------------------------------
def distance(st: CoffeeState, cfg=None, ctx=None) -> torch.Tensor:
    """(1/(1+d²))², doubled inside 6 cm, doubled again inside 2 cm for the spoon (reference)."""
    d = st.grip_distance  # (N, 2): arm i to object i
    r = (d**2 + 1.0).reciprocal() ** 2
    return r * (1 + (d < 0.06)) * (1 + (d < _const("inner_radius", d)))


def reach(st: CoffeeState, cfg, ctx=None) -> torch.Tensor:
    """1 - tanh(e / reach_scale) per arm, e = d + reach_lever·(θ_approach + θ_fingers): a slope over
    the whole approach. The reference kernel above is flat between the home pose (TCP 11-16 cm from
    the grasp sites) and its 6 cm step (0.95 vs 0.99), so alone it gives PPO nothing to climb there.
    With reach_lever > 0 a turned hand counts as farther away: by distance alone, a cup hand rolled
    45° at 2.5 cm (one pad over the rim, so it can never close around the cup) out-paid an aligned
    one at 5 cm, and stage-1 runs settled there (docs/notebook/2026-12-17-and-before.md)."""
    e = st.grip_distance
    if cfg.reach_lever:
        e = e + cfg.reach_lever * _axis_angles(st).sum(-1)
    return torch.rsub(torch.tanh(e / cfg.reach_scale), 1.0)


def target_grip_rot(st: CoffeeState) -> torch.Tensor:
    """(N, 2, 3, 3) TCP frame each arm should grasp with: `grasp_frame` carried along with the object.
    Computed once per state (rotation and grasp_pose share it); see `_target_grip_rot`."""
    return _once(st, "target_grip_rot", _target_grip_rot)


def _target_grip_rot(st: CoffeeState) -> torch.Tensor:
    """(N, 2, 3, 3) target TCP frames.

    Spoon: spoon frame @ grasp_frame("spoon") (the spoon's rest frame is the world frame). Cup: it is
    symmetric about its axis, so the frame is grasp_frame("cup") carried by the basis (h, up×h, up),
    h = horizontal (⟂ cup axis) direction from the cup arm's base to the cup, which is world x at
    rest. Equal to grasp_frame exactly for the objects at rest."""
    rot = st.obj_rot
    up = st.cup_up
    h = st.obj_pos[:, 1] - _const("cup_base", up)
    h = _unit(h - (h * up).sum(-1, keepdim=True) * up)
    basis = torch.stack([rot[:, 0], torch.stack([h, torch.cross(up, h, dim=-1), up], dim=-1)], dim=1)
    return basis @ _const("grasp_frames", rot)  # (N, 2, 3, 3) @ (2, 3, 3)


def _axis_cosines(st: CoffeeState) -> torch.Tensor:
    """(N, 2 arms, 2): cosines between the TCP's and the target's finger axes (y) and approach
    axes (z), once per state (rotation and grasp_pose share them)."""
    return _once(st, "axis_cos", lambda s: (s.grip_rot[..., 1:] * target_grip_rot(s)[..., 1:]).sum(-2))


def rotation(st: CoffeeState, cfg=None, ctx=None) -> torch.Tensor:
    """0.5·(sgn(a)a² + sgn(b)b²), a = TCP z · target z (approach), b = TCP y · target y (finger
    axis): 1 exactly in the grasp frame of control/grasp.py, per arm."""
    c = _axis_cosines(st)
    return 0.5 * (c * c.abs()).sum(-1)


def grasp_pose(st: CoffeeState, cfg, ctx=None) -> torch.Tensor:
    """1 - tanh(e / grasp_pose_scale) per arm, e = d + grasp_pose_lever·(θ_approach + θ_fingers): how
    exactly the hand sits in the grasp pose, with the angles (rad) between the TCP's approach axes
    and between its finger axes (either direction: the gripper is symmetric) and the target's. The
    reach kernel is nearly flat in the last centimetre and the rotation kernel (squared cosines) in
    the last 15 degrees, where a hand hovering just off the grasp pose with a slightly turned or
    tilted gripper has its pads beside the handle or on the cup's rim instead of around it."""
    e = st.grip_distance + cfg.grasp_pose_lever * _axis_angles(st).sum(-1)
    return torch.rsub(torch.tanh(e / cfg.grasp_pose_scale), 1.0)


def _axis_angles(st: CoffeeState) -> torch.Tensor:
    """(N, 2 arms, 2) angles (rad) between the TCP's and the target's finger axes (either
    direction: the gripper is symmetric) and approach axes."""
    c = _axis_cosines(st)
    return torch.stack([torch.acos(c[..., 0].abs().clamp(max=1.0)), torch.acos(c[..., 1].clamp(-1.0, 1.0))], -1)


CLOSING = 1  # index of the closing axis in the coordinates of `_pads_in_object`


def _pads_in_object(st: CoffeeState):
    """Pads of each arm in its object's grasp frame, as (N, 2 arms, 2 pads, 3) coordinates
    (across, closing axis, along), with each object's half-extents (2, 3) along the same axes.

    Spoon: its body frame (x = length, y = handle width = closing axis, z = thickness). Cup: a
    cylinder, so the closing axis is the TCP finger axis made horizontal (⟂ cup axis), `across` the
    horizontal perpendicular, `along` the cup axis measured from mid-height. Both objects in one
    batched product."""
    rot, pos, pads = st.obj_rot, st.obj_pos, st.pad_pos
    up = st.cup_up
    u = st.grip_rot[:, 1, :, 1]
    u = _unit(u - (u * up).sum(-1, keepdim=True) * up)
    cup_axes = torch.stack([torch.cross(up, u, dim=-1), u, up], dim=-1)  # (N, 3, 3) columns
    axes = torch.stack([rot[:, 0], cup_axes], dim=1)
    origin = torch.stack([pos[:, 0], pos[:, 1] + 0.5 * scene.CUP_HEIGHT * up], dim=1)
    return (pads - origin[:, :, None]) @ axes, _const("half", pads)


def _straddle(c: torch.Tensor, half: torch.Tensor) -> torch.Tensor:
    """Left and right pad coordinates `c` (..., 2) on opposite sides of ±(half - margin)."""
    return (c.abs() > (half - AROUND_MARGIN)[..., None]).all(-1) & (c.prod(-1) < 0)


def around(st: CoffeeState) -> torch.Tensor:
    """(N, 2) per arm: +0.5 for the pads on opposite sides of the object along the closing axis,
    +0.5 for each other axis along which both pads overlap the object; 1.5 = ready to close.
    Public: the 'auto' gripper mode closes the fingers on it."""
    return _once(st, "around", _around)


def _around(st: CoffeeState) -> torch.Tensor:
    c, half = _once(st, "pads", _pads_in_object)
    side = _straddle(c[..., CLOSING], half[:, CLOSING])
    over = (c.abs() < half[:, None]).all(2)  # (N, 2 arms, 3 axes): both pads within the extent
    return 0.5 * (over[..., 0].double() + over[..., 2] + side)


def around_term(st: CoffeeState, cfg=None, ctx=None) -> torch.Tensor:
    return around(st)


def finger(st: CoffeeState, cfg=None, ctx=None) -> torch.Tensor:
    """Per arm, with the pads fully around the object: how far the fingers have closed from wide
    open (0) onto the object's surface (1); a tenth of that beyond 2 cm from the grasp site."""
    c, half = _once(st, "pads", _pads_in_object)
    gap = (c[..., 0, CLOSING] - c[..., 1, CLOSING]).abs()
    closed = (torch.rsub(gap, 2 * FINGER_MAX) / _const("finger_travel", gap)).clamp(0, 1)
    near = st.grip_distance < NEAR
    scale = torch.where(near, 1.0, FAR_SCALE)
    return closed * scale * (around(st) >= 1.5)


def lift(st: CoffeeState, cfg, ctx=None) -> torch.Tensor:
    """Per object, held by both fingers: height above rest as a fraction of lift_height, up to 1."""
    return st.held * (st.obj_height / cfg.lift_height).clamp(0, 1)


# -- stages 2 and 3: insert, stir ----------------------------------------------------------------
def held(st: CoffeeState, cfg=None, ctx=None) -> torch.Tensor:
    """Per arm, its object held by both fingers: keeps the arms from letting go."""
    return st.held.double()


def _radial(st: CoffeeState) -> torch.Tensor:
    return torch.linalg.vector_norm(st.tip_local[:, :2], dim=1)


def insert_approach(st: CoffeeState, cfg, ctx=None) -> torch.Tensor:
    """1 - tanh(e / insert_approach_scale), e = distance from the spoon tip to the cup's entry point
    (on the cup axis, insert_entry_height above the rim): a slope over the whole transport. At the
    stage-2 start (objects lifted apart, tip ~0.6 m from the cup axis) insert_xy is flat (~0.002)."""
    entry = st.cup_rim + cfg.insert_entry_height * st.cup_up
    e = torch.linalg.vector_norm(st.spoon_tip - entry, dim=-1)
    return torch.rsub(torch.tanh(e / cfg.insert_approach_scale), 1.0)


def insert_xy(st: CoffeeState, cfg=None, ctx=None) -> torch.Tensor:
    """1/(1+(ρ/R)²): ρ = horizontal distance of the spoon tip from the cup axis, R the inner radius
    (scaled to the cup: a kernel in metres would be flat over the whole workspace)."""
    return ((_radial(st) / scene.CUP_INNER_R) ** 2 + 1.0).reciprocal()


def insert_align(st: CoffeeState, cfg=None, ctx=None) -> torch.Tensor:
    """cos of the angle between the spoon's long axis (toward the tip) and the cup's down axis."""
    return (st.spoon_axis * -st.cup_up).sum(-1).clamp(0, 1)


def insert_depth(st: CoffeeState, cfg, ctx=None) -> torch.Tensor:
    """Descent of the tip from the entry point (insert_entry_height above the rim) to
    insert_target_depth below the rim, as a fraction, while radially inside the inner wall, above
    the cup's floor (not under the cup) and with the cup upright as success needs (< upright_deg).
    Starting at the entry point, where insert_approach peaks, it outweighs approach's loss all the
    way down (counting from the rim left a dip in which PPO hovered); without the upright gate PPO
    tilted the cup 20-40 degrees to get the spoon in (docs/notebook/2026-12-17-and-before.md)."""
    p = st.tip_local
    ok = ((_radial(st) < scene.CUP_INNER_R) & (p[:, 2] > 2 * scene.CUP_BOTTOM_HALF)
          & success.cup_upright(st, cfg.upright_deg))
    top = scene.CUP_HEIGHT + cfg.insert_entry_height
    return ok * ((top - p[:, 2]) / (cfg.insert_entry_height + cfg.insert_target_depth)).clamp(0, 1)


def cup_upright(st: CoffeeState, cfg=None, ctx=None) -> torch.Tensor:
    """cos of the cup's tilt (clipped at 0)."""
    return st.cup_up[:, 2].clamp(0, 1)


def stir_inside(st: CoffeeState, cfg, ctx=None) -> torch.Tensor:
    """The insert condition (tip inside, both held, cup upright): where stirring counts."""
    return success.inserted(st, cfg.insert_depth, cfg.upright_deg).double()


def stir_progress(st: CoffeeState, cfg, ctx) -> torch.Tensor:
    """Tangential tip speed about the cup axis (m/s), signed by stir progress: ρ·Δ|swept angle|/dt.
    Moving on in the direction already swept pays; turning back costs the same, so back-and-forth
    nets zero (as the stir success counter). Scaled by ρ so that angle jitter near the axis is ~0."""
    delta = ctx.get("stir_delta") if ctx else None
    if delta is None:
        return torch.zeros(st.tip_local.shape[0], dtype=st.tip_local.dtype, device=st.tip_local.device)
    return (_radial(st) * delta / cfg.control_dt).clamp(-STIR_SPEED_CLIP, STIR_SPEED_CLIP)


def stir_streak(st: CoffeeState, cfg, ctx) -> torch.Tensor:
    """Turns swept without a break, what success counts, as a fraction of stir_turns (up to 1): a
    stir broken by a hard push or by leaving the cup starts again from 0, and so does this pay.
    stir_progress alone pays a broken stir as well as an unbroken one (measured: PPO stirred at
    the expert's speed with 0.3% success, docs/notebook/2026-12-17-and-before.md)."""
    turns = ctx.get("stir_turns") if ctx else None
    if turns is None:
        return torch.zeros(st.tip_local.shape[0], dtype=st.tip_local.dtype, device=st.tip_local.device)
    return (turns / cfg.stir_turns).clamp(0, 1)


def stir_force(st: CoffeeState, cfg, ctx=None) -> torch.Tensor:
    """Spoon-cup contact force above stir_max_force, in multiples of it (clipped at 5)."""
    return ((st.spoon_cup_force - cfg.stir_max_force).clamp_min(0) / cfg.stir_max_force).clamp(
        max=FORCE_EXCESS_CLIP)


def cup_still(st: CoffeeState, cfg=None, ctx=None) -> torch.Tensor:
    """Cup linear speed (m/s, clipped at 1)."""
    return torch.linalg.vector_norm(st.obj_lin_vel[:, 1], dim=-1).clamp(max=CUP_SPEED_CLIP)


# -- penalties of every stage ------------------------------------------------------------------
def action(st: CoffeeState, cfg=None, ctx=None) -> torch.Tensor:
    """Σa² over each arm's 9 actions."""
    return (st.actions.double() ** 2).unflatten(1, (2, -1)).sum(2)


def collision(st: CoffeeState, cfg, ctx=None) -> torch.Tensor:
    """Per arm, its contacts (with the table/shelves, the other arm's object) above collision_force,
    plus half an arm-arm contact above it (both arms share the blame)."""
    own = (st.arm_table_force > cfg.collision_force).double() + (st.arm_other_object_force > cfg.collision_force)
    return own + 0.5 * (st.arm_arm_force > cfg.collision_force)[:, None]


def arm_clearance(st: CoffeeState, cfg, ctx=None) -> torch.Tensor:
    """1 - clearance / clearance_margin in [0, 1]: 0 with the arms' wrists clearance_margin or more
    apart, 1 touching. A slope before the contact the collision term counts (at 50 N)."""
    return (1.0 - st.arm_clearance / cfg.clearance_margin).clamp(0, 1)


def fall(st: CoffeeState, cfg, ctx=None) -> torch.Tensor:
    """An object lost: the task's failure flags in ctx["fall"], else an object fall_margin below rest."""
    f = ctx.get("fall") if ctx else None
    if f is None:
        f = (st.obj_height < -cfg.fall_margin).any(1)
    return f.double()


def cup_tilt(st: CoffeeState, cfg, ctx=None) -> torch.Tensor:
    """Cup tilt beyond upright_deg, rad."""
    tilt = torch.acos(st.cup_up[:, 2].clamp(-1, 1))
    return (tilt - math.radians(cfg.upright_deg)).clamp_min(0)
