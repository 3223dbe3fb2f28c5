"""Insert and stir predicates on constructed states: tip inside vs beside the cup, upright vs
tilted, held vs merely touching, arms apart vs close, one full turn vs half a turn or
back-and-forth; the arms' clearance against MuJoCo's own geom distances."""
import math

import mujoco
import numpy as np
import pytest
import torch

import mixline
from mixline.sim import franka, scene
from mixline.tasks.coffee import success
from mixline.tasks.coffee.state import segment_distance


@pytest.fixture(scope="module")
def base_state():
    env = mixline.make_env("coffee/insert", num_envs=1, seed=0, joint_noise=0.0)
    env.reset()
    st = env.task.state()
    env.close()
    # Pretend both objects are held by both fingers; tests below switch that off where they need to.
    return st.replace(finger_contact=torch.ones(1, 2, 2, dtype=torch.bool))


def with_tip(st, local):
    """The state with the spoon tip at `local` in the cup's frame."""
    rot, pos = st.obj_rot[:, 1], st.obj_pos[:, 1]
    tip = pos + (rot @ torch.tensor(local, dtype=rot.dtype).view(1, 3, 1)).squeeze(-1)
    return st.replace(spoon_tip=tip)


def tilted(st, deg):
    a = math.radians(deg)
    r = torch.tensor([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]], dtype=torch.float64)
    rot = st.obj_rot.clone()
    rot[:, 1] = r
    return st.replace(obj_rot=rot)


H, R = scene.CUP_HEIGHT, scene.CUP_INNER_R


@pytest.mark.parametrize("local,inside", [
    ((0.0, 0.0, H - 0.03), True),  # on the axis, 3 cm below the rim
    ((0.02, 0.0, 0.03), True),  # near the wall, low
    ((0.0, 0.0, H - 0.005), False),  # only 5 mm below the rim: not deep enough (depth 1 cm)
    ((0.0, 0.0, H + 0.02), False),  # above the cup
    ((R + 0.004, 0.0, 0.05), False),  # in the wall / beside
    ((0.06, 0.0, 0.05), False),  # beside the cup
    ((0.0, 0.0, -0.01), False),  # under the cup
])
def test_tip_inside_cup(base_state, local, inside):
    st = with_tip(base_state, local)
    assert bool(success.tip_inside_cup(st, depth=0.01)[0]) == inside
    assert bool(success.inserted(st, depth=0.01, upright_deg=20)[0]) == inside


def test_insert_needs_upright_cup_and_both_objects_held(base_state):
    st = with_tip(base_state, (0.0, 0.0, 0.05))
    assert success.inserted(st, 0.01, 20)[0]
    assert success.inserted(tilted(st, 15), 0.01, 20)[0]
    assert not success.inserted(tilted(st, 25), 0.01, 20)[0]
    touching = st.finger_contact.clone()
    touching[:, 0, 1] = False  # spoon touched by one finger only
    assert not success.inserted(st.replace(finger_contact=touching), 0.01, 20)[0]


def test_insert_needs_the_arms_apart(base_state):
    st = with_tip(base_state, (0.0, 0.0, 0.05))
    near = lambda d: st.replace(arm_clearance=torch.tensor([d], dtype=torch.float64))
    assert success.arms_clear(near(0.03), 0.02)[0] and success.arms_clear(near(0.02), 0.02)[0]
    assert not success.arms_clear(near(0.005), 0.02)[0] and not success.arms_clear(near(-0.001), 0.02)[0]


def test_segment_distance_matches_dense_sampling():
    gen = torch.Generator().manual_seed(0)
    p0, p1, q0, q1 = torch.randn(4, 200, 3, generator=gen, dtype=torch.float64).unbind(0)
    q1[:20] = q0[:20] + 0.7 * (p1[:20] - p0[:20])  # parallel pairs
    s = torch.linspace(0, 1, 401, dtype=torch.float64)
    a = p0[:, None] + s[None, :, None] * (p1 - p0)[:, None]  # (200, 401, 3)
    b = q0[:, None] + s[None, :, None] * (q1 - q0)[:, None]
    dense = torch.cdist(a, b).flatten(1).min(1).values
    exact = segment_distance(p0, p1, q0, q1)
    assert (exact <= dense + 1e-12).all()  # never above any sampled pair
    assert (dense - exact).max() < 5e-3  # and as close as the sampling resolves


def test_arm_clearance_is_mujocos_distance_between_the_wrist_capsules():
    """Random arm poses (many overlapping or near): the state's clearance equals the least
    mj_geomDistance between the two arms' clearance capsules."""
    env = mixline.make_env("coffee/insert", num_envs=32, seed=0, joint_noise=0.0)
    env.reset()
    m, rng = env.backend.model, np.random.default_rng(0)
    caps = [[m.geom(e0[: -len("_end0")]).id for e0, _, _ in franka.clearance_capsules(a)] for a in scene.ARMS]
    qpos = env.backend.qpos.clone()
    q_adr = env.task.q_adr
    lo, hi = env.task.q_low.cpu().numpy(), env.task.q_high.cpu().numpy()
    for i in range(32):
        # arm joints near home, the wrists swung toward each other by a random amount
        qpos[i, q_adr] = torch.as_tensor(np.clip(env.task.home_q.cpu().numpy() + rng.normal(0, 1.2, 18), lo, hi))
    env.backend.qpos.copy_(qpos)
    ref, ft = [], np.zeros(6)
    for i in range(32):
        d = env.backend.world_data(i)
        d.qpos[:] = qpos[i].cpu().numpy()
        mujoco.mj_forward(m, d)
        env.backend.site_xpos[i] = torch.as_tensor(d.site_xpos)
        ref.append(min(mujoco.mj_geomDistance(m, d, a, b, 2.0, ft) for a in caps[0] for b in caps[1]))
    ours = env.task.state().arm_clearance.cpu().numpy()
    env.close()
    np.testing.assert_allclose(ours, ref, atol=1e-6)
    assert min(ref) < 0.02 and max(ref) > 0.1  # the poses include arms touching and arms apart


def sweep(base_state, angles, inside=True):
    prog = success.Progress(1, "cpu")
    turns = None
    for a in angles:
        st = with_tip(base_state, (0.015 * math.cos(a), 0.015 * math.sin(a), 0.04))
        turns = prog.stir(st, torch.tensor([inside]))
    return float(turns[0])


def test_stir_counts_full_turns_not_half_turns_or_back_and_forth(base_state):
    steps = 60
    one_turn = [2 * math.pi * k / steps for k in range(steps + 1)]
    assert sweep(base_state, one_turn) == pytest.approx(1.0, abs=1e-6)
    assert sweep(base_state, one_turn[: steps // 2 + 1]) == pytest.approx(0.5, abs=1e-6)
    reverse = [-a for a in one_turn]
    assert sweep(base_state, reverse) == pytest.approx(1.0, abs=1e-6)  # either direction
    wiggle = [0.5 * math.sin(k / 3) for k in range(200)]  # back and forth: no net sweep
    assert sweep(base_state, wiggle) < 0.1
    assert sweep(base_state, one_turn, inside=False) == 0.0


def test_stir_progress_resets_when_the_tip_leaves(base_state):
    prog = success.Progress(1, "cpu")
    steps = 40
    for k in range(steps):
        a = 2 * math.pi * k / steps
        st = with_tip(base_state, (0.015 * math.cos(a), 0.015 * math.sin(a), 0.04))
        inside = torch.tensor([k != 20])  # out of the cup for one step, halfway
        turns = prog.stir(st, inside)
    assert float(turns[0]) < 0.5
