"""Scripted expert (`mixline.control.expert`, `mixline expert`): it acts only through the 18-dim
action, solves grasp_lift and insert (from a bank it made itself), and the command reports and
saves banks."""
import json
import math

import numpy as np
import pytest
import torch

import mixline
from mixline.cli import main
from mixline.control.expert import CoffeeExpert, PandaKinematics, rot_exp, rot_log, solve_pose_ik
from mixline.data.state_bank import StateBank
from mixline.evaluation import run_episodes, save_success_bank, wilson_interval
from mixline.sim import scene
from mixline.sim.franka import Q_MAX, Q_MIN


def test_kinematics_match_the_simulated_panda_and_jacobian_is_the_derivative():
    import mujoco

    from mixline.sim.scene import build_coffee_model
    kin = PandaKinematics()
    g = torch.Generator().manual_seed(0)
    q = torch.rand(16, 7, generator=g, dtype=torch.float64) * 2 - 1
    pos, rot, jac = kin.fk_jac(q)
    m = build_coffee_model()
    d = mujoco.MjData(m)
    adr = [m.jnt_qposadr[m.joint(f"spoon_arm/joint{i}").id] for i in range(1, 8)]
    site = m.site("spoon_arm/grip").id
    for k in range(len(q)):  # the TCP ("grip" site) of the MJCF the same DH table generated
        d.qpos[adr] = q[k].numpy()
        mujoco.mj_kinematics(m, d)
        assert np.linalg.norm(d.site_xpos[site] - scene.SPOON_BASE - pos[k].numpy()) < 1e-3
        assert np.allclose(d.site_xmat[site].reshape(3, 3), rot[k].numpy(), atol=2e-3)
    eps = 1e-6
    for i in range(7):
        dq = torch.zeros(7, dtype=torch.float64)
        dq[i] = eps
        p2, r2, _ = kin.fk_jac(q + dq)
        assert torch.allclose((p2 - pos) / eps, jac[:, :3, i], atol=1e-5)
        assert torch.allclose(rot_log(r2 @ rot.transpose(1, 2)) / eps, jac[:, 3:, i], atol=1e-5)


def test_rotation_helpers_and_pose_ik_handle_half_turns():
    w = torch.tensor([[0.0, 0.0, 3.0], [0.3, -0.2, 0.1], [1e-10, 0.0, 0.0]], dtype=torch.float64)
    assert torch.allclose(rot_log(rot_exp(w)), w, atol=1e-9)
    # A goal half a turn away from the start about the approach axis: the exact log-map error
    # keeps pulling (a small-angle error vanishes there).
    kin = PandaKinematics()
    q0 = torch.tensor([scene.SPOON_ARM_HOME[:7]], dtype=torch.float64)
    p, r, _ = kin.fk_jac(q0)
    goal = r @ rot_exp(torch.tensor([[0.0, 0.0, -(math.pi - 0.05)]], dtype=torch.float64))
    _, err = solve_pose_ik(kin, q0, p, goal, torch.tensor(Q_MIN), torch.tensor(Q_MAX))
    assert float(err) < 1e-6


def test_wilson_interval():
    lo, hi = wilson_interval(0, 10)
    assert lo == 0.0 and abs(hi - 0.2775) < 1e-3
    lo, hi = wilson_interval(243, 256)
    assert 0.91 < lo < 0.92 and 0.97 < hi < 0.98
    lo, hi = wilson_interval(5, 5)
    assert abs(lo - 0.5655) < 1e-3 and hi == pytest.approx(1.0)


def test_expert_acts_only_through_bounded_actions_and_solves_grasp_lift():
    env = mixline.make_env("coffee/grasp_lift", num_envs=3, seed=0, episode_length=400)
    env.reset()
    expert = CoffeeExpert(env)
    gain = env.task.action_gain
    first_success = torch.full((3,), -1)
    for step in range(230):
        before = env.task.targets.clone()
        a = expert.act()
        assert a.shape == (3, 18) and a.dtype == torch.float32
        assert torch.isfinite(a).all() and a.abs().max() <= 1.0
        assert torch.equal(env.task.targets, before), "the expert must not write the joint targets"
        _, _, term, _, info = env.step(a)
        expect = torch.clamp(before + gain * a.double(), env.task.q_low, env.task.q_high)
        assert torch.allclose(env.task.targets, expect)
        assert not term.any(), {k: v for k, v in info.items() if k.startswith("failure/")}
        first_success[info["success"] & (first_success < 0)] = step
    assert (first_success > 0).all(), "every env lifts both objects"
    st = env.task.state()
    assert (st.obj_height > 0.12).all() and st.held.all()
    env.close()


@pytest.fixture(scope="module")
def grasp_bank(tmp_path_factory):
    env = mixline.make_env("coffee/grasp_lift", num_envs=3, seed=11, terminate_on_success=True)
    run = run_episodes(env, CoffeeExpert(env), 3, record_success_states=True)
    assert all(run.success) and len(run.success_states) == 3
    path = tmp_path_factory.mktemp("bank") / "grasp_lift_end.npz"
    save_success_bank(env, run, path, {"source": "test"})
    # The saved rows are the states at the success step: both objects held and lifted.
    env.set_physics_state([0, 1, 2], StateBank.load(path).states)
    st = env.task.state()
    assert st.held.all() and (st.obj_height >= 0.10).all()
    env.close()
    return path


def test_insert_from_a_bank_puts_the_tip_inside_the_cup(grasp_bank, tmp_path):
    env = mixline.make_env("coffee/insert", num_envs=3, seed=3, state_bank=str(grasp_bank),
                           terminate_on_success=True)
    run = run_episodes(env, CoffeeExpert(env), 3, record_success_states=True)
    assert all(run.success), run.failure
    assert max(run.length) < env.episode_length
    env.set_physics_state([0, 1, 2], np.stack([s for s, _ in run.success_states]))
    st = env.task.state()
    tip = st.tip_local
    assert (tip[:, :2].norm(dim=1) < scene.CUP_INNER_R - 0.01).all(), tip
    assert ((tip[:, 2] < scene.CUP_HEIGHT - 0.02) & (tip[:, 2] > 0.02)).all(), tip
    assert (st.spoon_cup_force < 1.0).all() and (st.arm_arm_force < 1.0).all()
    env.close()


def test_cli_expert_stir_builds_its_own_bank_and_saves_one(tmp_path, capsys):
    out = tmp_path / "stir_end.npz"
    rc = main(["expert", "--task", "coffee/stir", "--episodes", "2", "--num-envs", "2", "--seed", "5",
               "--save-bank", str(out), "--json", "--quiet"])
    assert rc == 0
    r = json.loads(capsys.readouterr().out)
    assert r["task"] == "coffee/stir" and r["episodes"] == 2
    assert r["success_rate"] == 1.0 and r["stage_success"] == {"stir": 1.0}
    assert r["start_bank"]["stages"]["grasp_lift"]["successes"] == 2
    assert r["start_bank"]["stages"]["insert"]["successes"] == 2
    assert 0 < r["mean_episode_length"] < r["episode_length"]
    assert r["saved_bank"]["rows"] == 2 and len(StateBank.load(out)) == 2


@pytest.mark.parametrize("args,needle", [
    (["--task", "coffee/full", "--save-bank", "x.npz"], "--save-bank"),
    (["--task", "coffee/grasp_lift", "--state-bank", "x.npz"], "--state-bank"),
    (["--episodes", "0"], "--episodes"),
    (["--video", "out.avi"], "--video"),
])
def test_cli_expert_bad_arguments(args, needle, capsys):
    rc = main(["expert", *args])
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith("mixline expert: error: ") and needle in err
