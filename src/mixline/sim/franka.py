"""Franka Emika Panda as MJCF, generated from the published kinematics and limits.

Body frames follow the modified (Craig) DH convention: frame i is reached from frame i-1 by
Rx(alpha_{i-1}) Tx(a_{i-1}) Rz(theta_i) Tz(d_i), so every hinge turns about its body's local z.
Collision shapes are capsules and boxes (fast, stable contacts on CPU and GPU). Links carry
`gravcomp="1"`: the real Panda's controller compensates gravity, and the reference simulation
disabled gravity on the arms.
"""
from __future__ import annotations

import math

import numpy as np

# (a_{i-1}, d_i, alpha_{i-1}) for joints 1..7, then the flange.
DH = (
    (0.0, 0.333, 0.0),
    (0.0, 0.0, -math.pi / 2),
    (0.0, 0.316, math.pi / 2),
    (0.0825, 0.0, math.pi / 2),
    (-0.0825, 0.384, -math.pi / 2),
    (0.0, 0.0, math.pi / 2),
    (0.088, 0.0, math.pi / 2),
)
FLANGE_D = 0.107
HAND_YAW = -math.pi / 4  # hand mounted on the flange, rotated about z
TCP_OFFSET = 0.1034  # fingertip centre point beyond the flange
FINGER_ORIGIN = 0.0584  # finger joint frames beyond the flange

Q_MIN = np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973])
Q_MAX = np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973])
DQ_MAX = np.array([2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61])
TAU_MAX = np.array([87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0])
LINK_MASS = (4.971, 0.647, 3.229, 3.588, 1.226, 1.667, 0.736)
HAND_MASS = 0.73
FINGER_MASS = 0.015
FINGER_MAX = 0.04  # each finger, metres
FINGER_FORCE = 70.0  # N, continuous grasp force

# PD gains of the position servos (reference: arm 400 / 80; PhysX finger gains are far too stiff
# for MuJoCo, so the fingers get a servo that saturates at the gripper's rated force; position
# stiffness is integrated explicitly, so the servo's natural frequency must suit the 240 Hz step).
ARM_KP, ARM_KV = 400.0, 80.0
# The finger's armature stands for the reflected inertia of the Franka Hand's screw drive, which
# resists being backdriven; kv is the servo's critical damping at that inertia, 2 sqrt(kp (m + a)).
# With armature 0.1 and kv 40 a finger ran at up to ~1 m/s, far faster than a screw-driven hand, and a
# pad dragged along the table slid 3-9 mm past its stop; now it runs at most ~0.1 m/s.
# kp: a finger closed on the spoon handle, the thinnest grasp here (6 mm from its stop), pushes with
# the hand's rated force; wider grasps saturate at it. With kp 1000 the spoon was squeezed with 6 N,
# a 5 N push pulled it out of the hand, and offline policies lost it in insert (docs/physics.md).
FINGER_ARMATURE = 10.0  # sqrt(kp / (m + armature)) * dt must stay well below 1 (0.14): kp is explicit
FINGER_KP = FINGER_FORCE / 0.006
FINGER_KV = 2.0 * math.sqrt(FINGER_KP * (FINGER_MASS + FINGER_ARMATURE))
ARM_ARMATURE = 0.1  # reflected rotor inertia; keeps the stiff servos stable at 240 Hz

# Joint limits. MuJoCo's default limit (time constant 0.02 s, impedance 0.9-0.95) let uniform random
# actions push the fingers 4.7 cm and joint 6 0.033 rad past their published ranges. Here the
# limit is as stiff as the timestep allows (time constant 2 dt, the floor MuJoCo's refsafe keeps;
# damping ratio 0.5) and nearly hard (impedance 0.9999), and it acts from `margin` inside the
# range, as a robot's controller brakes before its mechanical stop: a joint driven into its limit
# rests `margin` short of it. The arm's margin must cover one substep of a flung wrist (up to
# ~9 rad/s x 1/240 s under random actions); 0.01-0.02 rad let joint 6 through (docs/physics.md).
LIMIT_DAMPRATIO = 0.5
LIMIT_SOLIMP = (0.99, 0.9999, 0.001, 0.5, 2.0)
ARM_LIMIT_MARGIN = 0.03  # rad
FINGER_LIMIT_MARGIN = 0.0015  # m

# Collision capsules per link in its DH frame: (from, to, radius). Rough hulls of the real links.
LINK_CAPSULES = (
    (((0, 0, -0.19), (0, 0, -0.06), 0.06),),
    (((0, 0, -0.06), (0, 0, 0.06), 0.06), ((0, 0, 0), (0, -0.19, 0), 0.06)),
    (((0, 0, -0.12), (0, 0, 0), 0.06), ((0, 0, 0), (0.0825, 0, 0), 0.055)),
    (((0, 0, -0.05), (0, 0, 0.05), 0.055), ((0, 0, 0), (-0.04, 0.09, 0), 0.055)),
    (((0, 0, -0.26), (0, 0, -0.03), 0.055), ((0.07, 0, -0.36), (0.0, 0, -0.27), 0.04)),
    (((0, 0, -0.045), (0, 0, 0.015), 0.05), ((0, 0, 0), (0.088, 0, 0), 0.045)),
    (((0, 0, -0.03), (0, 0, 0.08), 0.043),),
)


HAND_CAPSULE = ((0, -0.085, 0.03), (0, 0.085, 0.03), 0.032)  # in the hand frame
# Links whose capsules, with the hand's, bound the arm's clearance to another arm (the parts two arms
# reaching to one spot meet with): each such capsule has a site at either end.
CLEARANCE_LINKS = (4, 5, 6, 7)


def clearance_capsules(prefix: str) -> list[tuple[str, str, float]]:
    """(site at one end, site at the other, radius) of each clearance capsule of arm `prefix`."""
    caps = [(f"{prefix}link{n}_c{k}", r) for n in CLEARANCE_LINKS for k, (_, _, r) in enumerate(LINK_CAPSULES[n - 1])]
    caps.append((f"{prefix}hand_c", HAND_CAPSULE[2]))
    return [(f"{name}_end0", f"{name}_end1", r) for name, r in caps]


def _capsule_xml(name: str, p0, p1, r, extra: str, sites: bool) -> str:
    out = f'<geom name="{name}" type="capsule" fromto="{_fmt(p0)} {_fmt(p1)}" size="{r}" {extra}/>'
    if sites:
        out += "".join(f'\n<site name="{name}_end{j}" pos="{_fmt(p)}" size="0.004" group="4"/>'
                       for j, p in enumerate((p0, p1)))
    return out


def _fmt(v) -> str:
    return " ".join(f"{float(x):.6g}" for x in v)


def _quat_rx(angle: float) -> tuple[float, float, float, float]:
    return (math.cos(angle / 2), math.sin(angle / 2), 0.0, 0.0)


def _link_pos(a: float, d: float, alpha: float) -> tuple[float, float, float]:
    # Tx(a) then Rx(alpha) applied to (0, 0, d).
    return (a, -math.sin(alpha) * d, math.cos(alpha) * d)


def arm_joint_names(prefix: str) -> list[str]:
    return [f"{prefix}joint{i}" for i in range(1, 8)] + [f"{prefix}finger_left", f"{prefix}finger_right"]


def _limit_xml(timestep: float, margin: float) -> str:
    return (f'solreflimit="{2 * timestep:.6g} {LIMIT_DAMPRATIO}" solimplimit="{_fmt(LIMIT_SOLIMP)}" '
            f'margin="{margin}"')


def panda_body_xml(prefix: str, pos, quat, material: str = "panda_white", timestep: float = 1.0 / 240.0) -> str:
    """The kinematic tree of one Panda, mounted at `pos` with orientation `quat` (w, x, y, z);
    `timestep` (the physics step) sets the joint limits' stiffness."""
    out = [f'<body name="{prefix}link0" pos="{_fmt(pos)}" quat="{_fmt(quat)}">',
           f'<geom name="{prefix}base" type="capsule" fromto="-0.04 0 0.07 -0.04 0 0.15" size="0.07" '
           f'material="{material}" mass="2.8"/>']
    closing = ["</body>"]
    for i, (a, d, alpha) in enumerate(DH):
        n = i + 1
        lo, hi = Q_MIN[i], Q_MAX[i]
        out.append(f'<body name="{prefix}link{n}" pos="{_fmt(_link_pos(a, d, alpha))}" '
                   f'quat="{_fmt(_quat_rx(alpha))}" gravcomp="1">')
        out.append(f'<joint name="{prefix}joint{n}" range="{lo:.4f} {hi:.4f}" armature="{ARM_ARMATURE}" '
                   f'damping="0.1" {_limit_xml(timestep, ARM_LIMIT_MARGIN)}/>')
        caps = LINK_CAPSULES[i]
        for k, (p0, p1, r) in enumerate(caps):
            out.append(_capsule_xml(f"{prefix}link{n}_c{k}", p0, p1, r,
                                    f'mass="{LINK_MASS[i] / len(caps):.4f}" material="{material}"',
                                    n in CLEARANCE_LINKS))
        closing.append("</body>")
    # Hand on the flange, then two prismatic fingers sliding along the hand's +y / -y.
    hq = (math.cos(HAND_YAW / 2), 0.0, 0.0, math.sin(HAND_YAW / 2))
    out.append(f'<site name="{prefix}flange" pos="0 0 {FLANGE_D}" size="0.005" group="4"/>')
    out.append(f'<body name="{prefix}hand" pos="0 0 {FLANGE_D}" quat="{_fmt(hq)}" gravcomp="1">')
    out.append(_capsule_xml(f"{prefix}hand_c", *HAND_CAPSULE, f'mass="{HAND_MASS}" material="{material}"', True))
    out.append(f'<site name="{prefix}grip" pos="0 0 {TCP_OFFSET}" size="0.006" rgba="1 0.3 0.3 1" group="4"/>')
    for side, sign in (("left", 1), ("right", -1)):
        out.append(f'<body name="{prefix}finger_{side}" pos="0 0 {FINGER_ORIGIN}" gravcomp="1">')
        out.append(f'<joint name="{prefix}finger_{side}" type="slide" axis="0 {sign} 0" range="0 {FINGER_MAX}" '
                   f'damping="2" armature="{FINGER_ARMATURE}" {_limit_xml(timestep, FINGER_LIMIT_MARGIN)}/>')
        # Outer finger body, then a high-friction pad whose inner face sits exactly at the joint value.
        out.append(f'<geom name="{prefix}finger_{side}_c" type="box" size="0.009 0.006 0.026" '
                   f'pos="0 {sign * 0.012} 0.026" mass="{FINGER_MASS * 0.7:.4f}" material="panda_dark"/>')
        out.append(f'<geom name="{prefix}pad_{side}" type="box" size="0.009 0.003 0.012" '
                   f'pos="0 {sign * 0.003} {TCP_OFFSET - FINGER_ORIGIN:.4f}" mass="{FINGER_MASS * 0.3:.4f}" '
                   f'friction="1.5 0.02 0.0002" condim="4" solref="0.01 1" material="panda_pad"/>')
        # Centre of the pad's inner face: where the finger touches a grasped object.
        out.append(f'<site name="{prefix}pad_{side}" pos="0 0 {TCP_OFFSET - FINGER_ORIGIN:.4f}" size="0.003" '
                   f'group="4"/>')
        out.append("</body>")
    out.append("</body>")
    out.extend(closing)
    return "\n".join(out)


def panda_actuator_xml(prefix: str) -> str:
    lines = []
    for i in range(7):
        lines.append(f'<position name="{prefix}act{i + 1}" joint="{prefix}joint{i + 1}" kp="{ARM_KP}" kv="{ARM_KV}" '
                     f'ctrlrange="{Q_MIN[i]:.4f} {Q_MAX[i]:.4f}" forcerange="{-TAU_MAX[i]} {TAU_MAX[i]}"/>')
    for side in ("left", "right"):
        lines.append(f'<position name="{prefix}act_finger_{side}" joint="{prefix}finger_{side}" kp="{FINGER_KP}" '
                     f'kv="{FINGER_KV}" ctrlrange="0 {FINGER_MAX}" forcerange="{-FINGER_FORCE} {FINGER_FORCE}"/>')
    return "\n".join(lines)


def panda_body_names(prefix: str) -> list[str]:
    return [f"{prefix}link{i}" for i in range(8)] + [f"{prefix}hand", f"{prefix}finger_left", f"{prefix}finger_right"]


def panda_exclude_xml(prefix: str) -> str:
    """No collisions between the links of one arm: the joint limits keep the real arm clear of
    itself, and spurious capsule overlaps near the wrist would only cost solver time."""
    names = panda_body_names(prefix)
    return "\n".join(f'<exclude body1="{a}" body2="{b}"/>'
                     for i, a in enumerate(names) for b in names[i + 1:])
