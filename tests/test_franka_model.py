"""The Panda model against the published kinematics and limits (REFERENCE.md section 4).

The DH table and limits are typed in here again on purpose: the test checks the generated MJCF
against the published numbers, not against the constants it was generated from.
"""
import math

import mujoco
import numpy as np
import pytest

from mixline.sim.scene import ARMS, CUP_BASE, SPOON_BASE, build_coffee_model

PUBLISHED_DH = [  # (a_{i-1}, d_i, alpha_{i-1}), Craig convention
    (0, 0.333, 0), (0, 0, -math.pi / 2), (0, 0.316, math.pi / 2), (0.0825, 0, math.pi / 2),
    (-0.0825, 0.384, -math.pi / 2), (0, 0, math.pi / 2), (0.088, 0, math.pi / 2)]
Q_MIN = [-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973]
Q_MAX = [2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973]
TAU_MAX = [87, 87, 87, 87, 12, 12, 12]
LINK_MASS = [4.971, 0.647, 3.229, 3.588, 1.226, 1.667, 0.736]


def dh_flange(q):
    t = np.eye(4)
    for (a, d, alpha), th in zip(PUBLISHED_DH, q):
        ca, sa, ct, st = math.cos(alpha), math.sin(alpha), math.cos(th), math.sin(th)
        t = t @ np.array([[ct, -st, 0, a], [st * ca, ct * ca, -sa, -sa * d],
                          [st * sa, ct * sa, ca, ca * d], [0, 0, 0, 1]])
    return t @ np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0.107], [0, 0, 0, 1.0]])


@pytest.fixture(scope="module")
def model():
    return build_coffee_model()


@pytest.mark.parametrize("arm,base", [(ARMS[0], SPOON_BASE), (ARMS[1], CUP_BASE)])
def test_flange_pose_matches_dh_forward_kinematics(model, arm, base):
    d = mujoco.MjData(model)
    rng = np.random.default_rng(0)
    adr = [model.jnt_qposadr[model.joint(f"{arm}joint{i}").id] for i in range(1, 8)]
    site = model.site(f"{arm}flange").id
    for _ in range(50):
        q = rng.uniform(Q_MIN, Q_MAX)
        d.qpos[adr] = q
        mujoco.mj_kinematics(model, d)
        ref = dh_flange(q)
        assert np.linalg.norm(d.site_xpos[site] - (ref[:3, 3] + base)) < 1e-3
        # Orientation too: angle between the two frames under 0.1 degree.
        r = d.site_xmat[site].reshape(3, 3).T @ ref[:3, :3]
        angle = math.acos(np.clip((np.trace(r) - 1) / 2, -1, 1))
        assert angle < math.radians(0.1)


def test_tcp_is_0_1034_beyond_flange_and_hand_rotated(model):
    d = mujoco.MjData(model)
    mujoco.mj_kinematics(model, d)
    for arm in ARMS:
        f, g = model.site(f"{arm}flange").id, model.site(f"{arm}grip").id
        rf = d.site_xmat[f].reshape(3, 3)
        offset = rf.T @ (d.site_xpos[g] - d.site_xpos[f])
        np.testing.assert_allclose(offset, [0, 0, 0.1034], atol=1e-9)
        rel = rf.T @ d.site_xmat[g].reshape(3, 3)  # hand yaw of -pi/4 about the flange z axis
        assert math.atan2(rel[1, 0], rel[0, 0]) == pytest.approx(-math.pi / 4, abs=1e-5)


@pytest.mark.parametrize("arm", ARMS)
def test_joint_ranges_limits_and_masses_are_published(model, arm):
    for i in range(7):
        j = model.joint(f"{arm}joint{i + 1}")
        assert j.type[0] == mujoco.mjtJoint.mjJNT_HINGE
        np.testing.assert_allclose(j.range, [Q_MIN[i], Q_MAX[i]], atol=1e-4)
        a = model.actuator(f"{arm}act{i + 1}")
        np.testing.assert_allclose(a.forcerange, [-TAU_MAX[i], TAU_MAX[i]])
        np.testing.assert_allclose(a.ctrlrange, [Q_MIN[i], Q_MAX[i]], atol=1e-4)
        assert model.body(f"{arm}link{i + 1}").mass[0] == pytest.approx(LINK_MASS[i], abs=1e-3)
    for side in ("left", "right"):
        j = model.joint(f"{arm}finger_{side}")
        assert j.type[0] == mujoco.mjtJoint.mjJNT_SLIDE
        np.testing.assert_allclose(j.range, [0, 0.04])


def test_arm_does_not_collide_with_itself_but_with_the_other_arm(model):
    """Self-collision filtering: every pair of one arm's bodies is excluded, pairs across arms are not."""
    pairs = {(model.exclude_signature[k] >> 16, model.exclude_signature[k] & 0xFFFF) for k in range(model.nexclude)}
    bodies = {arm: [b for b in range(model.nbody) if model.body(b).name.startswith(arm)] for arm in ARMS}
    for arm in ARMS:
        for a in bodies[arm]:
            for b in bodies[arm]:
                if a < b:
                    assert (a, b) in pairs
    assert not any((a, b) in pairs or (b, a) in pairs for a in bodies[ARMS[0]] for b in bodies[ARMS[1]])


def test_servos_hold_a_pose_without_sagging(model):
    """Gravity compensation plus PD servos: after 1 s the arm stays within 1 mrad of its targets.
    Open fingers rest where their limit starts to act, `FINGER_LIMIT_MARGIN` inside 4 cm."""
    from mixline.sim.franka import FINGER_LIMIT_MARGIN, FINGER_MAX
    from mixline.sim.scene import CUP_ARM_HOME, SPOON_ARM_HOME
    d = mujoco.MjData(model)
    home = np.array(SPOON_ARM_HOME + CUP_ARM_HOME)
    adr = [model.jnt_qposadr[model.joint(n).id] for arm in ARMS
           for n in [f"{arm}joint{i}" for i in range(1, 8)] + [f"{arm}finger_left", f"{arm}finger_right"]]
    d.qpos[adr] = home
    d.ctrl[:] = home
    mujoco.mj_step(model, d, 240)
    rest = np.minimum(home, np.tile([np.inf] * 7 + [FINGER_MAX - FINGER_LIMIT_MARGIN] * 2, 2))
    assert np.abs(d.qpos[adr] - rest).max() < 1e-3


def test_joint_limits_hold_under_random_actions():
    """Uniform random actions with contacts (16 coffee envs, 300 steps, both gripper modes): no arm
    joint goes more than 0.01 rad, no finger more than 2 mm past the published range."""
    from mixline.bench.joint_limits import run_check
    r = run_check(num_envs=16, steps=300, seeds=(0, 4))
    assert r["arm_max_rad"] <= 0.01, r["runs"]
    assert r["finger_max_m"] <= 0.002, r["runs"]


def test_joint_limit_check_fails_with_mujocos_default_limits():
    """The check can fail: with MuJoCo's default limit parameters (the model before the fix) the
    fingers go centimetres past their range."""
    from mixline.bench.joint_limits import worst_excess
    from mixline.envs.registry import make_env
    env = make_env("coffee/grasp_lift", num_envs=16, seed=0, gripper="learned")
    m = env.mj_model
    limited = np.flatnonzero(m.jnt_limited)
    m.jnt_solref[limited] = (0.02, 1.0)
    m.jnt_solimp[limited] = (0.9, 0.95, 0.001, 0.5, 2.0)
    m.jnt_margin[limited] = 0.0
    fingers = [m.joint(f"{a}finger_{s}").id for a in ARMS for s in ("left", "right")]
    m.dof_armature[m.jnt_dofadr[fingers]] = 0.1
    servos = [m.actuator(f"{a}act_finger_{s}").id for a in ARMS for s in ("left", "right")]
    m.actuator_gainprm[servos, 0], m.actuator_biasprm[servos, 1] = 1000.0, -1000.0  # the servo of then
    m.actuator_biasprm[servos, 2] = -40.0
    try:
        w = worst_excess(env, steps=300, seed=0)
    finally:
        env.close()
    assert w[:, 7:].max() > 0.01  # > 1 cm
