"""Stage-1 success and failure predicates on states that should and should not count."""
import dataclasses
from pathlib import Path

import mujoco
import numpy as np
import pytest
import torch

import mixline
from mixline.control.grasp import grasp_waypoints

HOLD = 10


def make(**kw):
    env = mixline.make_env("coffee/grasp_lift", num_envs=1, seed=0, joint_noise=0.0, num_threads=1,
                           success_hold_steps=HOLD, episode_length=2000, **kw)
    env.reset()
    return env


def drive(env, arms, close=True, lift=0.15, hold_steps=60, cup_offset=(0.0, 0.0, 0.0)):
    """Scripted grasp (and lift) with the given arms through the env's joint targets; the cup
    grasped `cup_offset` (m, world frame) away from its grasp site."""
    d = env.backend.datas[0]
    shift = {"spoon": np.zeros(3), "cup": np.array(cup_offset)}
    plans = {obj: grasp_waypoints(obj, d.site(f"{obj}_grasp").xpos.copy() + shift[obj], lift=lift) for obj in arms}
    zero = torch.zeros(1, 18)
    log = []

    def go(key_from, key_to, fingers, steps):
        for k in range(steps):
            f = min(1.0, (k + 1) / (0.8 * steps))
            for obj, (pre, at, up) in plans.items():
                wp = {"pre": pre, "at": at, "up": up}
                col = 0 if obj == "spoon" else 9
                env.task.targets[0, col:col + 7] = torch.tensor(wp[key_from] + (wp[key_to] - wp[key_from]) * f)
                env.task.targets[0, col + 7:col + 9] = fingers
            _, _, term, _, info = env.step(zero)
            log.append((bool(info["grasp_lift_now"][0]), bool(info["success"][0]), bool(term[0])))

    for obj, (pre, *_ ) in plans.items():  # start above the object
        col = 0 if obj == "spoon" else 9
        env.task.targets[0, col:col + 7] = torch.tensor(pre)
    go("pre", "pre", 0.04, 40)
    go("pre", "at", 0.04, 40)
    go("at", "at", 0.04, 30)
    go("at", "at", 0.0 if close else 0.04, 30)
    go("at", "up", 0.0 if close else 0.04, 70)
    go("up", "up", 0.0 if close else 0.04, hold_steps)
    return log


def test_both_objects_held_and_lifted_succeeds_after_hold_steps():
    env = make()
    log = drive(env, ["spoon", "cup"])
    now = [x[0] for x in log]
    succ = [x[1] for x in log]
    assert not any(x[2] for x in log), "no failure termination while grasping"
    first = now.index(True)
    assert not any(succ[:first + HOLD - 1]), "success needs HOLD consecutive steps"
    assert succ[first + HOLD - 1] and succ[-1]
    env.close()


@pytest.mark.parametrize("case", ["fingers_open", "only_spoon", "only_cup", "lifted_5cm"])
def test_incomplete_grasp_lift_does_not_count(case):
    env = make()
    if case == "fingers_open":
        log = drive(env, ["spoon", "cup"], close=False)
    elif case == "lifted_5cm":
        log = drive(env, ["spoon", "cup"], lift=0.05)
    else:
        log = drive(env, ["spoon" if case == "only_spoon" else "cup"])
    assert not any(x[0] or x[1] for x in log)
    env.close()


def test_a_cup_pinched_3cm_off_its_grasp_site_is_held_and_lifted_but_no_success():
    """Both fingers on the cup and lifted, but 3 cm above its grasp site: not a stage-1 success
    (its grasp site is farther than hold_radius from the TCP)."""
    env = make()
    log = drive(env, ["spoon", "cup"], cup_offset=(0.0, 0.0, 0.03))
    st = env.task.state()
    assert bool(st.held[0].all()) and bool((st.obj_height[0] >= 0.10).all()), (st.held, st.obj_height)
    assert float(st.grip_distance[0, 1]) > env.task.cfg.hold_radius
    assert not any(x[0] or x[1] for x in log)
    env.close()


def _edit_state(env, fn):
    m = env.mj_model
    st = env.get_physics_state([0])
    d = mujoco.MjData(m)
    mujoco.mj_setState(m, d, st[0], mujoco.mjtState.mjSTATE_FULLPHYSICS)
    fn(m, d)
    mujoco.mj_getState(m, d, st[0], mujoco.mjtState.mjSTATE_FULLPHYSICS)
    env.set_physics_state([0], st)


@pytest.mark.parametrize("failure", ["dropped", "cup_tipped", "ejected", "unsafe_pose"])
def test_failures_terminate_and_are_named(failure):
    env = make()
    env.step(torch.zeros(1, 18))

    def edit(m, d):
        spoon = m.joint("spoon").qposadr[0]
        cup = m.joint("cup").qposadr[0]
        if failure == "dropped":
            d.qpos[spoon:spoon + 3] = [0.3, 0.6, 0.003]  # spoon lying on the table, off its rest
        elif failure == "cup_tipped":
            a = np.radians(75)  # tilted 75 degrees about x, standing a little above its shelf
            d.qpos[cup + 2] += 0.05
            d.qpos[cup + 3:cup + 7] = [np.cos(a / 2), np.sin(a / 2), 0, 0]
        elif failure == "ejected":
            d.qpos[cup + 2] = 1.5
        else:  # cup arm's elbow nearly straight: the singular configuration
            d.qpos[m.joint("cup_arm/joint4").qposadr[0]] = ELBOW

    # -0.105: past the 0.05 rad safety margin, short of the 0.03 rad at which the limit acts; the
    # elbow's target goes there too, so its servo does not pull it back within the step.
    ELBOW = -0.105
    _edit_state(env, edit)
    if failure == "unsafe_pose":
        env.task.targets[0, 9 + 3] = ELBOW  # cup arm (columns 9-17), joint 4
    _, _, term, trunc, info = env.step(torch.zeros(1, 18))
    assert bool(term[0]) and not bool(trunc[0])
    assert bool(info[f"failure/{failure}"][0])
    assert "final_obs" in info  # auto-reset happened
    env.close()


def test_tilt_below_limit_and_resting_objects_are_not_failures():
    env = make()
    def edit(m, d):
        cup = m.joint("cup").qposadr[0]
        a = np.radians(30)
        d.qpos[cup + 2] += 0.03
        d.qpos[cup + 3:cup + 7] = [np.cos(a / 2), np.sin(a / 2), 0, 0]
    _edit_state(env, edit)
    _, _, term, _, info = env.step(torch.zeros(1, 18))
    assert not bool(term[0]) and not bool(info["failure"][0])
    env.close()


def test_physics_fault_in_one_world_terminates_only_that_world():
    env = mixline.make_env("coffee/grasp_lift", num_envs=3, seed=0, num_threads=1)
    env.reset()
    env.step(torch.zeros(3, 18))
    env.backend.datas[1].qvel[:] = np.nan  # diverged world; MuJoCo resets it and warns
    _, _, term, _, info = env.step(torch.zeros(3, 18))
    assert term.tolist() == [False, True, False]
    assert info["failure/physics_fault"].tolist() == [False, True, False]
    obs, _, term, *_ = env.step(torch.zeros(3, 18))
    assert torch.isfinite(obs).all() and not term.any()
    env.close()


@pytest.mark.parametrize("observe_stage", [False, True])
def test_full_task_advances_through_the_stages_in_order(monkeypatch, observe_stage):
    """coffee/full: stage k+1 counts only after stage k succeeded; conditions are scripted here.
    With observe_stage, the observation after each step carries the stage reached in that step."""
    from mixline.tasks.coffee import success as S
    script = {"lift": False, "insert": False, "turns": 0.0}
    monkeypatch.setattr(S, "arm_lifted_and_held", lambda st, h, r: torch.tensor([[script["lift"]] * 2]))
    monkeypatch.setattr(S, "inserted", lambda st, d, u: torch.tensor([script["insert"]]))
    monkeypatch.setattr(S.Progress, "stir", lambda self, st, stirring: torch.where(
        stirring, torch.tensor([script["turns"]], dtype=torch.float64), 0.0))
    env = mixline.make_env("coffee/full", num_envs=1, seed=0, success_hold_steps=3, drop_grace_steps=10**6,
                           observe_stage=observe_stage)
    obs = env.reset()
    assert obs.shape == (1, 77 if observe_stage else 74) and env.obs_dim == obs.shape[1]

    def run(steps, **cond):
        script.update(cond)
        for _ in range(steps):
            obs, _, term, _, info = env.step(torch.zeros(1, 18))
        stage = int(info["stage_reached"][0])
        if observe_stage:  # one-hot of the stage worked on; the stir entry stays set after the end
            assert obs[0, 74:].tolist() == [float(k == min(stage, 2)) for k in range(3)]
        return stage, bool(info["success"][0])

    assert run(5, insert=True, turns=2.0) == (0, False)  # inserting before grasping counts for nothing
    assert run(2, lift=True, insert=False) == (0, False)  # held for 2 of 3 steps
    assert run(1) == (1, False)
    assert run(2, lift=False, insert=True) == (1, False)  # the insert streak starts afresh
    assert run(1) == (2, False)
    assert run(1, turns=0.5) == (2, False)
    assert run(1, turns=1.0) == (3, True)
    env.close()


def test_observe_stage_is_for_the_full_task_and_stage_policies_read_its_base_entries():
    from mixline.config import ConfigError
    from mixline.train.actor import PolicyActor
    with pytest.raises(ConfigError, match="observe_stage"):
        mixline.make_env("coffee/insert", num_envs=1, observe_stage=True)
    env = mixline.make_env("coffee/full", num_envs=2, seed=0, num_threads=1, observe_stage=True)
    env.reset()

    class Linear(torch.nn.Linear):  # a policy reports its input width as obs_dim
        obs_dim, action_dim = property(lambda s: s.in_features), property(lambda s: s.out_features)

    seen = []
    stage_policy = Linear(74, 18)
    stage_policy.register_forward_pre_hook(lambda m, x: seen.append(x[0].shape))
    PolicyActor(env, stage_policy).act()
    assert seen == [(2, 74)]  # the stage entries are cut off for a policy of the shared 74
    assert PolicyActor(env, Linear(77, 18)).act().shape == (2, 18)
    with pytest.raises(ConfigError, match="maps 75 -> 18"):
        PolicyActor(env, Linear(75, 18))
    env.close()


def test_auto_gripper_closes_only_around_the_object():
    env = make(gripper="auto")
    close_cmd = torch.zeros(1, 18)
    close_cmd[0, [7, 8, 16, 17]] = -1.0  # the policy asks to close: ignored in auto mode
    for _ in range(10):
        env.step(close_cmd)
    assert torch.allclose(env.task.targets[0, [7, 8, 16, 17]], torch.full((4,), 0.04, dtype=torch.float64))
    log = drive(env, ["spoon", "cup"], close=False)  # the script never closes: auto mode does
    assert any(x[1] for x in log), "auto gripper grasps and the lift succeeds"
    assert float(env.task.targets[0, 7]) == 0.0 and float(env.task.targets[0, 16]) == 0.0
    env.close()


def test_auto_gripper_keeps_a_held_object_when_around_fails(monkeypatch):
    from mixline.tasks.coffee import rewards as R
    env = make(gripper="auto", auto_hold=True)
    drive(env, ["spoon", "cup"], close=False)
    assert bool(env.task.state().held.all())
    monkeypatch.setattr(R, "around", lambda st: torch.zeros(st.q.shape[0], 2, dtype=torch.float64))
    for _ in range(20):  # the pads no longer count as around (the object shifted in the hand)
        env.step(torch.zeros(1, 18))
    st = env.task.state()
    assert torch.equal(env.task.targets[0, [7, 8, 16, 17]], torch.zeros(4, dtype=torch.float64))
    assert bool(st.held.all()) and bool((st.obj_height > 0.1).all())  # still held and lifted
    env.close()


def test_auto_hold_keeps_an_object_in_hand_through_lost_contact(monkeypatch):
    """A closed gripper whose fingers lose contact for a moment stays closed while its object is
    within hold_radius of the TCP; with hold_radius 0 the same moment lets go."""
    from mixline.tasks.coffee import rewards as R
    from mixline.tasks.coffee.state import CoffeeState

    def after_contact_loss(radius):
        env = make(gripper="auto", auto_hold=True, hold_radius=radius)
        drive(env, ["spoon", "cup"], close=False)
        with monkeypatch.context() as m:
            m.setattr(R, "around", lambda st: torch.zeros(st.q.shape[0], 2, dtype=torch.float64))
            m.setattr(CoffeeState, "held", property(lambda self: torch.zeros(self.q.shape[0], 2, dtype=torch.bool)))
            env.step(torch.zeros(1, 18))
            env.step(torch.zeros(1, 18))
            fingers = env.task.targets[0, [7, 8, 16, 17]].clone()
        env.close()
        return fingers

    assert torch.equal(after_contact_loss(0.02), torch.zeros(4, dtype=torch.float64))
    assert torch.allclose(after_contact_loss(0.0), torch.full((4,), 0.04, dtype=torch.float64))


def test_insert_counts_a_drop_only_when_the_object_leaves_the_hand(monkeypatch):
    """Stage 2: both fingers off the object for longer than drop_grace_steps is a drop only when
    the object is also out of hold_radius."""
    from mixline.tasks.coffee.state import CoffeeState
    monkeypatch.setattr(CoffeeState, "held", property(lambda self: torch.zeros(self.q.shape[0], 2, dtype=torch.bool)))
    env = mixline.make_env("coffee/insert", num_envs=1, seed=0, drop_grace_steps=0, num_threads=1)
    env.reset()
    task = env.task
    st = task.state()
    near = torch.linalg.vector_norm(st.grasp_pos - st.grip_pos, dim=-1)
    task.cfg = dataclasses.replace(task.cfg, hold_radius=float(near.max()) + 0.01)  # both in hand
    assert not bool(task.failures(st)["dropped"][0])
    task.cfg = dataclasses.replace(task.cfg, hold_radius=float(near.min()) / 2)  # neither
    assert bool(task.failures(st)["dropped"][0])
    env.close()


def test_auto_hold_never_closes_an_open_gripper_on_contact_alone(monkeypatch):
    from mixline.tasks.coffee import rewards as R
    from mixline.tasks.coffee.state import CoffeeState
    env = make(gripper="auto", auto_hold=True)
    monkeypatch.setattr(R, "around", lambda st: torch.zeros(st.q.shape[0], 2, dtype=torch.float64))
    monkeypatch.setattr(CoffeeState, "held", property(lambda self: torch.ones(self.q.shape[0], 2, dtype=torch.bool)))
    for _ in range(5):  # both fingers "touch" but were never closed by the around rule
        env.step(torch.zeros(1, 18))
    assert torch.allclose(env.task.targets[0, [7, 8, 16, 17]], torch.full((4,), 0.04, dtype=torch.float64))
    env.close()


def test_truncate_on_success_ends_the_episode_without_terminating(monkeypatch):
    from mixline.tasks.coffee import success as S
    monkeypatch.setattr(S, "arm_lifted_and_held", lambda st, h, r: torch.ones(st.q.shape[0], 2, dtype=torch.bool))
    env = mixline.make_env("coffee/grasp_lift", num_envs=1, seed=0, success_hold_steps=3, truncate_on_success=True)
    env.reset()
    flags = []
    for _ in range(3):
        _, _, term, trunc, info = env.step(torch.zeros(1, 18))
        flags.append((bool(term[0]), bool(trunc[0]), bool(info["success"][0])))
    assert flags == [(False, False, False), (False, False, False), (False, True, True)]
    assert "final_obs" in info and int(info["episode"]["length"][0]) == 3 and bool(info["episode"]["success"][0])
    env.close()
    with pytest.raises(mixline.config.ConfigError, match="exclude each other"):
        mixline.make_env("coffee/grasp_lift", 1, terminate_on_success=True, truncate_on_success=True)


# stage-1 success states (objects lifted in hand)
INSERT_BANK = str(Path(__file__).resolve().parents[1] / "checkpoints/insert/start_states_eval.npz")


@pytest.mark.parametrize("stage_reached, expect", [(0, True), (1, False), (2, False)])
def test_full_task_subgoal_is_stage_ones_only(stage_reached, expect):
    # The wait rule's per-arm sub-goal (object lifted and held) belongs to grasp_lift: once the full
    # task moves on it must read False, or a chained policy's wait rule freezes an arm mid-insert.
    env = mixline.make_env("coffee/full", num_envs=3, seed=1, state_bank=INSERT_BANK, gripper="auto", auto_hold=True)
    env.reset(1)
    env.task.progress.stage_reached[:] = stage_reached
    _, _, _, _, info = env.step(torch.zeros(3, env.action_dim))
    assert info["grasp_lift_now"].all()  # the objects are lifted and held in every case
    assert bool(info["subgoal"].all()) is expect and bool(info["subgoal"].any()) is expect
