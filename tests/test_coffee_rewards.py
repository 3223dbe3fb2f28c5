"""Reward terms on constructed states: each moves the right way, the rotation term peaks in the
grasp frame of control/grasp.py, `around` reads 1.5 only with the pads straddling the object, the
full task's stage offsets order the stages, and the env reports the terms it sums."""
import itertools
import math

import numpy as np
import pytest
import torch

import mixline
from mixline.config import ConfigError
from mixline.control.grasp import grasp_waypoints
from mixline.sim import scene
from mixline.tasks.coffee import reward_table as RT
from mixline.tasks.coffee import rewards as R
from mixline.tasks.coffee import success
from mixline.tasks.coffee.frames import grasp_frame

H, RIN = scene.CUP_HEIGHT, scene.CUP_INNER_R


@pytest.fixture(scope="module")
def env():
    e = mixline.make_env("coffee/grasp_lift", 1, seed=0, joint_noise=0.0)
    e.reset()
    yield e
    e.close()


@pytest.fixture(scope="module")
def st(env):
    return env.task.state()


@pytest.fixture(scope="module")
def cfg(env):
    return env.task.cfg


def f(x):
    """Env 0's value, summed over the arms for per-arm terms."""
    return float(x[0].sum())


def increasing(vals):
    return all(a < b for a, b in itertools.pairwise(vals))


def rot_x(deg):
    a = math.radians(deg)
    return torch.tensor([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]],
                        dtype=torch.float64)


def at_grasp(st, spoon_gap=0.0059, cup_gap=0.0321):
    """TCPs at the grasp sites in the grasp frames, pads `gap` either side along the finger axis."""
    rot = torch.stack([torch.tensor(grasp_frame(o)) for o in ("spoon", "cup")])[None]
    pos = st.grasp_pos.clone()
    y = rot[..., 1]  # (1, 2, 3)
    gaps = torch.tensor([spoon_gap, cup_gap], dtype=torch.float64).view(1, 2, 1)
    pads = torch.stack([pos + gaps * y, pos - gaps * y], dim=2)
    return st.replace(grip_pos=pos, grip_rot=rot, pad_pos=pads)


def with_tip(st, local):
    rot, pos = st.obj_rot[:, 1], st.obj_pos[:, 1]
    return st.replace(spoon_tip=pos + (rot @ torch.tensor(local, dtype=rot.dtype).view(1, 3, 1)).squeeze(-1))


# -- stage 1 ----------------------------------------------------------------------------------
def test_distance_grows_as_the_tcp_approaches(st):
    grasp = st.grasp_pos
    vals = []
    for d in (0.3, 0.1, 0.05, 0.03, 0.01, 0.0):
        g = grasp.clone()
        g[..., 2] += d
        vals.append(f(R.distance(st.replace(grip_pos=g))))
    assert increasing(vals)
    assert vals[-1] == pytest.approx(4 + 2)  # spoon doubled twice, cup once


def test_reach_slopes_all_the_way_from_the_home_distance(st, cfg):
    grasp = st.grasp_pos
    vals = []
    for d in (0.16, 0.12, 0.08, 0.04, 0.02, 0.0):
        g = grasp.clone()
        g[..., 2] += d
        vals.append(f(R.reach(st.replace(grip_pos=g), cfg)))
    assert increasing(vals)
    assert vals[-1] == pytest.approx(2.0)
    assert vals[1] - vals[0] > 0.05  # where the reference kernel is flat (0.95 vs 0.99)


def test_reach_lever_pays_an_aligned_hand_farther_out_over_a_rolled_one_nearer(st, cfg):
    import dataclasses
    g = at_grasp(st)
    z = g.grip_rot[..., 2]  # approach axes

    def cup_reach(c, back, roll_deg):
        a = math.radians(roll_deg)
        roll = torch.tensor([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]],
                            dtype=torch.float64)  # about the TCP's own approach axis
        return float(R.reach(g.replace(grip_pos=g.grip_pos - back * z, grip_rot=g.grip_rot @ roll), c)[0, 1])

    # the stuck pose of docs/RESULTS.md: rolled 45 deg at 2.5 cm, against aligned at 5 cm
    assert cup_reach(cfg, 0.025, 45) > cup_reach(cfg, 0.05, 0)  # distance alone prefers the rolled hand
    lever = dataclasses.replace(cfg, reach_lever=0.05)
    assert cup_reach(lever, 0.025, 45) < cup_reach(lever, 0.05, 0)
    assert cup_reach(lever, 0.0, 0) == pytest.approx(1.0)  # the grasp pose still pays in full
    with pytest.raises(ConfigError, match="reach_lever"):
        mixline.make_env("coffee/grasp_lift", 1, reach_lever=-1.0)


def test_grasp_pose_peaks_only_in_the_exact_grasp_pose(st, cfg):
    g = at_grasp(st)
    best = f(R.grasp_pose(g, cfg))
    assert best == pytest.approx(2.0)
    near = []
    for d in (0.02, 0.01, 0.005, 0.0):  # still climbing in the last centimetre
        p = g.grip_pos.clone()
        p[..., 2] += d
        near.append(f(R.grasp_pose(g.replace(grip_pos=p), cfg)))
    assert increasing(near) and near[1] < 0.6 * best
    c, s_ = math.cos(math.radians(10)), math.sin(math.radians(10))
    rot_z = torch.tensor([[c, -s_, 0], [s_, c, 0], [0, 0, 1]], dtype=torch.float64)
    for r in (rot_x(10), rot_z):  # a hand tilted or turned by 10 deg at the grasp site is paid much less
        assert f(R.grasp_pose(g.replace(grip_rot=g.grip_rot @ r), cfg)) < 0.8 * best
    flipped = g.grip_rot.clone()
    flipped[..., :2] = -flipped[..., :2]  # fingers swapped (180 deg about the approach): same pose
    assert f(R.grasp_pose(g.replace(grip_rot=flipped), cfg)) == pytest.approx(best)


def test_rotation_is_maximal_in_the_grasp_frame(st):
    # The resting objects' target frames are exactly grasp_frame.
    tgt = R.target_grip_rot(st)[0]
    for k, o in enumerate(("spoon", "cup")):
        assert torch.allclose(tgt[k], torch.tensor(grasp_frame(o)), atol=1e-3)
    g = at_grasp(st)
    best = f(R.rotation(g))
    assert best == pytest.approx(2.0, abs=1e-3)
    for arm in (0, 1):
        for deg in (10, 45, 90):
            rot = g.grip_rot.clone()
            rot[:, arm] = rot[:, arm] @ rot_x(deg)  # roll about the TCP x
            assert f(R.rotation(g.replace(grip_rot=rot))) < best - 1e-3


def test_cup_rotation_target_follows_the_cup_axis_not_its_spin(st):
    # The cup spun about its own axis: same target; tilted: the target tilts with it.
    rot = st.obj_rot.clone()
    c, s = math.cos(1.0), math.sin(1.0)
    rot[:, 1] = torch.tensor([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=torch.float64)
    assert torch.allclose(R.target_grip_rot(st.replace(obj_rot=rot))[0, 1], torch.tensor(grasp_frame("cup")),
                          atol=1e-3)
    rot[:, 1] = rot_x(20)
    tgt = R.target_grip_rot(st.replace(obj_rot=rot))[0, 1]
    assert float(tgt[:, 2] @ rot[0, 1][:, 2]) == pytest.approx(-math.sin(math.radians(60)), abs=1e-6)


def test_around_is_1p5_only_with_pads_on_opposite_sides(st):
    g = at_grasp(st)
    assert R.around(g)[0].tolist() == [1.5, 1.5]
    assert R.around(at_grasp(st, 0.04, 0.04))[0].tolist() == [1.5, 1.5]  # open, straddling
    for arm in (0, 1):
        pads = g.pad_pos.clone()
        pads[:, arm, 1] = pads[:, arm, 0]  # both pads on the left side
        a = R.around(g.replace(pad_pos=pads))[0]
        assert a[arm] == 1.0 and a[1 - arm] == 1.5
        up = g.pad_pos.clone()
        up[:, arm, :, 2] += 0.05  # both pads 5 cm higher: above the spoon handle / the cup's rim
        assert R.around(g.replace(pad_pos=up))[0, arm] == 1.0
    assert f(R.around_term(g)) == 3.0


def test_finger_grows_as_the_pads_close_and_needs_around(st):
    spoon = [f(R.finger(at_grasp(st, s, 0.04))) for s in (0.04, 0.03, 0.02, 0.01, 0.0059)]
    cup = [f(R.finger(at_grasp(st, 0.04, s))) for s in (0.04, 0.037, 0.034, 0.0321)]
    for vals in (spoon, cup):
        assert vals[0] == pytest.approx(0, abs=1e-9) and increasing(vals)
        assert vals[-1] == pytest.approx(1.0, abs=0.02)
    g = at_grasp(st, 0.0059, 0.0321)
    far = g.grasp_pos.clone()
    far[..., 0] += 0.03  # object 3 cm away along x (pads still around the spoon handle)
    assert f(R.finger(g.replace(grasp_pos=far))) < 0.5 * f(R.finger(g))
    pads = g.pad_pos.clone()
    pads[:, 0, 1] = pads[:, 0, 0]
    assert f(R.finger(g.replace(pad_pos=pads))) == pytest.approx(cup[-1])  # spoon arm's share: 0


def test_lift_grows_with_height_only_when_held(st, cfg):
    held = torch.ones(1, 2, 2, dtype=torch.bool)
    vals = [f(R.lift(st.replace(finger_contact=held, obj_height=torch.tensor([[h, h]])), cfg))
            for h in (-0.01, 0.0, 0.03, 0.06, 0.1)]
    assert vals[0] == vals[1] == 0 and increasing(vals[1:])
    assert vals[-1] == pytest.approx(2.0)
    loose = held.clone()
    loose[:, :, 1] = False
    assert f(R.lift(st.replace(finger_contact=loose, obj_height=torch.tensor([[0.1, 0.1]])), cfg)) == 0


def test_action_penalty_grows_with_action(st):
    vals = [f(R.action(st.replace(actions=torch.full((1, 18), a)))) for a in (0.0, 0.3, -0.6, 1.0)]
    assert vals == pytest.approx([0, 18 * 0.09, 18 * 0.36, 18])


def test_real_grasp_scores_full_marks():
    """Drive both arms through the IK grasp of control/grasp.py and close: the terms agree."""
    env = mixline.make_env("coffee/grasp_lift", 1, seed=0, joint_noise=0.0)
    env.reset()
    task = env.task
    home = task.targets.clone()
    goal = home.clone()
    grasp = task.state().grasp_pos[0].numpy()
    for arm, obj in enumerate(("spoon", "cup")):
        goal[0, 9 * arm: 9 * arm + 7] = torch.tensor(grasp_waypoints(obj, grasp[arm])[1])
    zero = torch.zeros(1, 18)
    for k in range(90):  # approach (interpolated targets), settle, close
        task.targets = home + (goal - home) * min(1.0, (k + 1) / 40)
        if k >= 60:
            task.targets[0, [7, 8, 16, 17]] = 0.0
        env.step(zero)
    st = task.state()
    assert R.around(st)[0].tolist() == [1.5, 1.5]
    assert bool(st.held.all())
    assert f(R.finger(st)) > 1.9 and f(R.rotation(st)) > 1.99 and f(R.distance(st)) > 5.9
    env.close()


# -- stages 2 and 3 -----------------------------------------------------------------------------
def test_insert_terms_grow_over_and_into_the_cup(st, cfg):
    xy = [f(R.insert_xy(with_tip(st, (r, 0.0, H + 0.02)))) for r in (0.2, 0.08, 0.03, 0.01, 0.0)]
    assert increasing(xy) and xy[-1] == 1.0
    top = H + cfg.insert_entry_height  # the entry point, where insert_approach peaks
    depth = [f(R.insert_depth(with_tip(st, (0.005, 0.0, z)), cfg)) for z in (top + 0.01, top, H, H - 0.03, H - 0.05)]
    assert depth[0] == depth[1] == 0 and depth[1] < depth[2] < depth[3] < depth[4] == 1.0
    # No dip on the way down from the entry point: what depth gains beats what approach loses.
    total = [f(cfg.w_insert_depth * R.insert_depth(s, cfg) + cfg.w_insert_approach * R.insert_approach(s, cfg))
             for s in (with_tip(st, (0.0, 0.0, z)) for z in (top, top - 0.01, H, H - 0.02, H - 0.04))]
    assert increasing(total)
    # The cup tilted past upright_deg: the tip in the cup earns no depth (success would not count).
    inside = with_tip(st, (0.0, 0.0, H - 0.03))
    a = math.radians(cfg.upright_deg + 5)
    tilt = torch.tensor([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]], dtype=torch.float64)
    rot = st.obj_rot.clone()
    rot[:, 1] = tilt @ rot[:, 1]
    tilted = with_tip(st.replace(obj_rot=rot, cup_up=rot[:, 1, :, 2]), (0.0, 0.0, H - 0.03))  # same tip, cup frame
    assert torch.allclose(tilted.tip_local, inside.tip_local)
    assert f(R.insert_depth(inside, cfg)) > 0.5 and f(R.insert_depth(tilted, cfg)) == 0
    assert f(R.insert_depth(with_tip(st, (0.05, 0.0, H - 0.03)), cfg)) == 0  # beside the cup
    assert f(R.insert_depth(with_tip(st, (0.0, 0.0, -0.02)), cfg)) == 0  # under it
    rot = st.obj_rot.clone()
    down = torch.tensor([[0, 0, 1], [0, 1, 0], [-1, 0, 0]], dtype=torch.float64)  # spoon x -> world -z
    vals = []
    for deg in (90, 45, 20, 0):
        rot[:, 0] = down @ torch.tensor([[math.cos(math.radians(deg)), 0, -math.sin(math.radians(deg))],
                                         [0, 1, 0], [math.sin(math.radians(deg)), 0, math.cos(math.radians(deg))]],
                                        dtype=torch.float64)
        vals.append(f(R.insert_align(st.replace(obj_rot=rot))))
    assert vals[0] == pytest.approx(0, abs=1e-9) and increasing(vals)
    assert vals[-1] == pytest.approx(1.0)
    assert f(R.cup_upright(st)) == pytest.approx(1.0, abs=1e-6)


def test_insert_approach_slopes_from_afar_to_the_entry_point(st, cfg):
    entry = st.cup_rim + cfg.insert_entry_height * st.cup_up
    vals = [f(R.insert_approach(st.replace(spoon_tip=entry + torch.tensor([[0.0, d, 0.0]], dtype=entry.dtype)), cfg))
            for d in (0.6, 0.4, 0.2, 0.05, 0.0)]
    assert increasing(vals) and vals[-1] == pytest.approx(1.0)
    assert vals[1] - vals[0] > 0.05  # a usable slope where insert_xy is flat


def test_held_counts_objects_in_both_fingers(st):
    c = torch.ones(1, 2, 2, dtype=torch.bool)
    assert f(R.held(st.replace(finger_contact=c))) == 2
    c[:, 1, 0] = False
    assert f(R.held(st.replace(finger_contact=c))) == 1


def stir_sweep(st, cfg, angles, radius=0.015, streaks=None, out_at=()):
    """Progress per step of a tip swept through `angles` inside the cup (outside, beyond the wall,
    at the steps in `out_at`); the stir_streak values go to `streaks`."""
    held = st.replace(finger_contact=torch.ones(1, 2, 2, dtype=torch.bool))
    prog, out = success.Progress(1, "cpu"), []
    for k, a in enumerate(angles):
        r = 0.05 if k in out_at else radius
        s = with_tip(held, (r * math.cos(a), r * math.sin(a), 0.04))
        stirring = success.inserted(s, cfg.insert_depth, cfg.upright_deg)
        kept, swept = stirring & prog.was_stirring, prog.stir_angle.abs()
        turns = prog.stir(s, stirring)
        ctx = {"stir_delta": torch.where(kept, prog.stir_angle.abs() - swept, 0.0), "stir_turns": turns}
        out.append(f(R.stir_progress(s, cfg, ctx)))
        if streaks is not None:
            streaks.append(f(R.stir_streak(s, cfg, ctx)))
        assert f(R.stir_inside(s, cfg)) == (0.0 if k in out_at else 1.0)
    return out


def test_stir_progress_pays_either_direction_but_not_back_and_forth(st, cfg):
    step = 2 * math.pi / 300  # 1.9 cm/s at 1.5 cm: below the clip
    fwd = stir_sweep(st, cfg, [k * step for k in range(20)])
    back = stir_sweep(st, cfg, [-k * step for k in range(20)])
    assert fwd[0] == 0 and min(fwd[1:]) > 0 and fwd[1:] == pytest.approx(back[1:])
    assert fwd[1] == pytest.approx(0.015 * step / cfg.control_dt)  # tangential speed, m/s
    wobble = stir_sweep(st, cfg, [0, step, 2 * step, step, 0])
    assert sum(wobble) == pytest.approx(0, abs=1e-9) and wobble[3] < 0
    assert f(R.stir_progress(st, cfg, {})) == 0
    fast = stir_sweep(st, cfg, [k * 2 * math.pi / 30 for k in range(3)])  # 19 cm/s: clipped
    assert fast[1] == pytest.approx(R.STIR_SPEED_CLIP)


def test_stir_streak_pays_the_unbroken_turns_and_restarts_after_a_break(st, cfg):
    step = 2 * math.pi / 60
    streak, broken = [], []
    stir_sweep(st, cfg, [k * step for k in range(75)], streaks=streak)
    assert increasing(streak[:61]) and streak[30] == pytest.approx(0.5 / cfg.stir_turns) and streak[-1] == 1.0
    progress = stir_sweep(st, cfg, [k * step for k in range(40)], streaks=broken, out_at={20})
    assert broken[19] == pytest.approx(19 / 60 / cfg.stir_turns) and broken[20] == broken[21] == 0
    assert broken[39] == pytest.approx(18 / 60 / cfg.stir_turns)  # counting again from the step after
    assert progress[22] > 0  # stir_progress pays the broken stir all the same
    assert f(R.stir_streak(st, cfg, {})) == 0


def test_stir_force_and_cup_still_penalties(st, cfg):
    force = [f(R.stir_force(st.replace(spoon_cup_force=torch.tensor([x])), cfg)) for x in (0, 4.9, 7.5, 20, 1e4)]
    assert force[:2] == [0, 0] and force[2] == pytest.approx(0.5) and force[3] > force[2] and force[4] == 5.0
    vel = st.obj_lin_vel.clone()
    speeds = []
    for v in (0.0, 0.05, 0.2):
        vel[:, 1] = torch.tensor([v, 0, 0])
        speeds.append(f(R.cup_still(st.replace(obj_lin_vel=vel))))
    assert speeds == pytest.approx([0, 0.05, 0.2])


# -- penalties of every stage -------------------------------------------------------------------
def test_collision_only_above_threshold(st, cfg):
    assert f(R.collision(st, cfg)) == 0
    for field, value in (("arm_table_force", torch.tensor([[49.0, 10.0]])),
                         ("arm_other_object_force", torch.tensor([[0.0, 49.0]])),
                         ("arm_arm_force", torch.tensor([49.]))):
        assert f(R.collision(st.replace(**{field: value}), cfg)) == 0
    hard = st.replace(arm_table_force=torch.tensor([[51.0, 0.0]]), arm_other_object_force=torch.tensor([[0.0, 80.0]]),
                      arm_arm_force=torch.tensor([600.0]))
    assert f(R.collision(hard, cfg)) == 3


def test_fall_and_cup_tilt(st, cfg):
    assert f(R.fall(st, cfg)) == 0 and f(R.fall(st, cfg, {"fall": torch.tensor([True])})) == 1
    assert f(R.fall(st.replace(obj_height=torch.tensor([[-0.06, 0.0]])), cfg)) == 1
    tilts = []
    for deg in (0, 15, 30, 50):
        rot = st.obj_rot.clone()
        rot[:, 1] = rot_x(deg)
        tilts.append(f(R.cup_tilt(st.replace(obj_rot=rot), cfg)))
    assert tilts[0] == tilts[1] == 0 and tilts[2] == pytest.approx(math.radians(10)) and tilts[3] > tilts[2]


# -- composition --------------------------------------------------------------------------------
def test_full_task_stage_offsets_order_the_stages(st, cfg):
    off = RT.stage_offsets(cfg)
    bounds = [RT._bounds(cfg, names) for names in RT.STAGE_TERMS] + [(0.0, 0.0)]
    for k in range(3):  # worst of stage k+1 beats best of stage k
        assert off[k + 1] + bounds[k + 1][0] >= off[k] + bounds[k][1] + cfg.stage_bonus - 1e-9
    # On constructed states: the same physics state pays strictly more in a later stage.
    for s in (st, at_grasp(st), with_tip(at_grasp(st), (0.0, 0.0, 0.05))):
        totals = []
        for k in range(4):
            terms = RT.stage_rewards(s, cfg, torch.tensor([k]), {"stir_delta": torch.tensor([0.01])}, offset=True).terms
            assert float(terms["stage_offset"][0]) == pytest.approx(off[k])
            totals.append(f(torch.stack(list(terms.values())).sum(0)))
        assert increasing(totals), totals


def test_arm_clearance_penalty_ramps_from_the_margin_to_contact(st, cfg):
    at = lambda d: f(R.arm_clearance(st.replace(arm_clearance=torch.tensor([d], dtype=torch.float64)), cfg))
    m = cfg.clearance_margin
    assert at(m) == 0 and at(2 * m) == 0
    assert at(m / 2) == pytest.approx(0.5) and at(0.0) == 1 and at(-0.01) == 1


def test_term_values_stay_in_their_declared_ranges(st, cfg):
    gen = torch.Generator().manual_seed(0)
    for _ in range(20):
        s = st.replace(grip_pos=st.grasp_pos + 0.05 * torch.randn(1, 2, 3, generator=gen, dtype=torch.float64),
                       actions=2 * torch.rand(1, 18, generator=gen) - 1,
                       spoon_tip=st.obj_pos[:, 1] + 0.06 * torch.rand(1, 3, generator=gen, dtype=torch.float64))
        ctx = {"stir_delta": torch.randn(1, generator=gen, dtype=torch.float64)}
        for name, t in RT.TERMS.items():
            v = f(t.fn(s, cfg, ctx))
            assert t.range[0] - 1e-9 <= v <= t.range[1] + 1e-9, name


def test_each_term_is_declared_once_with_the_config_keys_it_reads():
    """A term's table line names the config keys its function reads (checked against its source),
    each term's weight is the config key w_<name> with the line's weight as default, and the stage
    lists are the tables themselves."""
    import dataclasses
    import inspect
    import re

    from mixline.tasks.coffee import CoffeeConfig
    from mixline.tasks.coffee.terminations import FAILURES
    fields = {f.name: f.default for f in dataclasses.fields(CoffeeConfig)}
    for t in RT.TERMS.values():
        assert set(re.findall(r"cfg\.(\w+)", inspect.getsource(t.fn))) == set(t.params), t.name
        assert set(t.params) <= set(fields) and fields[f"w_{t.name}"] == t.weight, t.name
    assert {k[2:] for k in fields if k.startswith("w_")} == set(RT.TERMS)  # no weight without a term
    names = [t.name for table in RT.STAGE_TERMS for t in table]
    assert names.count("held") == 2 and names.count("insert_depth") == 2  # one object in two stages
    for t in FAILURES:
        read = set(re.findall(r"cfg\.(\w+)|c\.(\w+)", inspect.getsource(t.fn)))
        assert {a or b for a, b in read} <= set(t.params) | {"stage"} and set(t.params) <= set(fields), t.name


def test_arm_split_credits_each_arm_with_its_own_terms(st, cfg):
    stage = torch.tensor([0])
    base = RT.stage_rewards(st, cfg, stage, split_arms=True)
    assert base.per_arm.shape == (1, 2)
    assert float(base.per_arm.sum()) == pytest.approx(float(torch.stack(list(base.terms.values())).sum()))
    g = st.grip_pos.clone()
    g[:, 1] += torch.tensor([0.0, 0.0, 0.3], dtype=g.dtype)  # only the cup arm's hand moves away
    moved = RT.stage_rewards(st.replace(grip_pos=g), cfg, stage, split_arms=True).per_arm
    assert float(moved[0, 0]) == pytest.approx(float(base.per_arm[0, 0]))  # the spoon arm's share is untouched
    assert float(moved[0, 1]) < float(base.per_arm[0, 1]) - 0.1
    assert RT.stage_rewards(st, cfg, stage).per_arm is None  # computed only on request


@pytest.mark.parametrize("name", ["coffee/grasp_lift", "coffee/insert", "coffee/stir", "coffee/full"])
def test_env_reward_is_the_sum_of_the_reported_terms(name):
    env = mixline.make_env(name, 2, seed=0, group_rewards=True)
    env.reset()
    stage = {"coffee/grasp_lift": 0, "coffee/insert": 1, "coffee/stir": 2, "coffee/full": 0}[name]
    for _ in range(3):
        _, reward, *_, info = env.step(torch.rand(2, 18, generator=env.generator) * 2 - 1)
    terms = info["reward_terms"]
    on = lambda terms: {t.name for t in terms if RT.weight(env.task.cfg, t.name) != 0}  # zero weights: skipped
    expect = on(RT.STAGE_TERMS[stage] + RT.COMMON_TERMS)
    if name == "coffee/full":
        expect = on({t for table in RT.STAGE_TERMS for t in table} | set(RT.COMMON_TERMS)) | {"stage_offset"}
    assert set(terms) == expect
    assert torch.allclose(reward, torch.stack(list(terms.values())).sum(0).float())
    assert torch.allclose(info["group_reward"].sum(1), reward, atol=1e-5)  # the arms' shares add up
    assert reward.dtype == torch.float32 and float(terms["action"].max()) < 0
    env.close()


def test_weights_are_config_keys_of_any_sign():
    env = mixline.make_env("coffee/grasp_lift", 1, seed=0, w_distance=-1.0, w_action=0)
    env.reset()
    _, _, _, _, info = env.step(torch.zeros(1, 18))
    assert float(info["reward_terms"]["distance"][0]) < 0 and "action" not in info["reward_terms"]  # 0 = off
    env.close()
    with pytest.raises(ConfigError):
        mixline.make_env("coffee/grasp_lift", 1, w_lift=float("nan"))
    with pytest.raises(ConfigError):
        mixline.make_env("coffee/grasp_lift", 1, w_lift="heavy")
    assert np.isfinite(RT.stage_offsets(env.task.cfg)).all()
