"""The batched env API: shapes, the 74-entry observation, action mapping, seeding, resets, errors."""
import mujoco
import numpy as np
import pytest
import torch

import mixline
from mixline.config import ConfigError
from mixline.tasks.coffee import OBS_LAYOUT


@pytest.fixture(scope="module")
def env():
    e = mixline.make_env("coffee/grasp_lift", num_envs=4, seed=0, num_threads=2)
    yield e
    e.close()


def rand_actions(n, steps, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.rand((steps, n, 18), generator=g) * 2 - 1


def test_shapes_dtypes_and_info(env):
    obs = env.reset()
    assert (env.num_envs, env.obs_dim, env.action_dim) == (4, 74, 18)
    assert obs.shape == (4, 74) and obs.dtype == torch.float32 and obs.device == env.device
    obs, rew, term, trunc, info = env.step(torch.zeros(4, 18))
    assert rew.shape == (4,) and term.dtype == torch.bool and trunc.dtype == torch.bool
    assert info["success"].shape == (4,)
    assert isinstance(env.mj_model, mujoco.MjModel)


def test_observation_layout_matches_simulator_state(env):
    env.reset()
    obs, *_ = env.step(rand_actions(4, 1)[0])
    m, d = env.mj_model, env.backend.datas[2]
    o = obs[2].double()
    sl = lambda k: slice(*OBS_LAYOUT[k])
    assert sum(b - a for a, b in OBS_LAYOUT.values()) == 74
    arm_q = [d.joint(f"{arm}{j}").qpos[0] for arm in ("spoon_arm/", "cup_arm/")
             for j in [f"joint{i}" for i in range(1, 8)] + ["finger_left", "finger_right"]]
    np.testing.assert_allclose(o[sl("spoon_arm_q")], arm_q[:9], atol=1e-6)
    np.testing.assert_allclose(o[sl("cup_arm_q")], arm_q[9:], atol=1e-6)
    lo, hi = m.jnt_range[[m.joint("spoon_arm/joint1").id]][0]
    np.testing.assert_allclose(o[0], 2 * (arm_q[0] - lo) / (hi - lo) - 1, atol=1e-6)
    np.testing.assert_allclose(o[sl("spoon_pos")], d.body("spoon").xpos, atol=1e-6)
    np.testing.assert_allclose(o[sl("cup_quat")], d.body("cup").xquat, atol=1e-6)
    np.testing.assert_allclose(o[sl("spoon_to_spoon_gripper")],
                               d.site("spoon_grasp").xpos - d.site("spoon_arm/grip").xpos, atol=1e-6)
    dof = [m.joint(f"cup_arm/joint{i}").dofadr[0] for i in range(1, 8)]
    np.testing.assert_allclose(o[sl("cup_arm_qd")][:7], 0.1 * d.qvel[dof], atol=1e-6)
    assert o.abs().max() <= 5.0


def test_relative_joint_target_control_and_clamping():
    env = mixline.make_env("coffee/grasp_lift", num_envs=2, seed=1)
    env.reset()
    t0 = env.task.targets.clone()
    a = torch.zeros(2, 18)
    a[0, 0], a[1, 7] = 1.0, -1.0  # spoon joint1 up at full speed; env 1 closes a finger
    env.step(a)
    dt, scale = 1 / 60, 7.5
    assert env.backend.ctrl[0, 0].item() == pytest.approx(t0[0, 0].item() + dt * scale * 1.0)
    assert env.backend.ctrl[1, 7].item() == pytest.approx(t0[1, 7].item() - 0.1 * dt * scale)
    assert torch.equal(env.backend.ctrl[0, 1:], t0[0, 1:])
    for _ in range(40):  # saturating actions: targets stop at the joint limits
        env.step(torch.ones(2, 18) * 5)  # out-of-range actions are clipped to [-1, 1]
    assert torch.allclose(env.backend.ctrl, env.task.q_high.expand(2, 18))
    env.close()


def test_same_seed_same_rollout_different_seed_differs():
    acts = rand_actions(3, 30, seed=5)

    def rollout(seed, threads):
        e = mixline.make_env("coffee/grasp_lift", num_envs=3, seed=seed, num_threads=threads)
        out = [e.reset()] + [e.step(a)[0] for a in acts]
        e.close()
        return torch.stack(out)

    a, b = rollout(7, 1), rollout(7, 2)
    assert torch.equal(a, b)  # identical across runs and thread counts
    assert not torch.allclose(a[0], rollout(8, 1)[0])


def test_time_limit_truncates_and_auto_resets():
    env = mixline.make_env("coffee/grasp_lift", num_envs=2, seed=0, episode_length=5)
    env.reset()
    acts = rand_actions(2, 5)
    for k in range(5):
        obs, rew, term, trunc, info = env.step(acts[k])
        assert bool(trunc.all()) == (k == 4)
    assert not term.any()
    final = info["final_obs"]
    assert not torch.allclose(final, obs)
    assert torch.equal(obs[:, 18:27], torch.zeros(2, 9))  # fresh episode: arms at rest
    assert torch.equal(info["episode"]["length"], torch.tensor([5, 5]))
    assert int(env.episode_step.max()) == 0
    env.close()


def test_a_caller_can_end_chosen_episodes_as_time_outs():
    """step(actions, truncate=mask): those episodes end after this step, truncated (bootstrapped
    like a time-out), recorded and reset; the others run on."""
    env = mixline.make_env("coffee/grasp_lift", num_envs=3, seed=0)
    env.reset()
    acts = rand_actions(3, 3)
    env.step(acts[0])
    obs, rew, term, trunc, info = env.step(acts[1], torch.tensor([False, True, False]))
    assert trunc.tolist() == [False, True, False] and info["done"].tolist() == [False, True, False]
    assert info["episode"]["env_ids"].tolist() == [1] and info["episode"]["length"].tolist() == [2]
    assert env.episode_step.tolist() == [2, 0, 2]
    env.close()


def test_physics_state_round_trip_reproduces_the_future():
    a_env = mixline.make_env("coffee/grasp_lift", num_envs=2, seed=3)
    b_env = mixline.make_env("coffee/grasp_lift", num_envs=2, seed=99)
    a_env.reset(), b_env.reset()
    acts = rand_actions(2, 20, seed=2)
    for k in range(10):
        a_env.step(acts[k])
    state = a_env.get_physics_state([0, 1])
    assert state.shape == (2, mujoco.mj_stateSize(a_env.mj_model, mujoco.mjtState.mjSTATE_FULLPHYSICS))
    b_env.set_physics_state([0, 1], state)
    b_env.task.targets[:] = a_env.task.targets  # the controller's targets are not physics state
    for k in range(10, 20):
        oa, *_ = a_env.step(acts[k])
        ob, *_ = b_env.step(acts[k])
    assert torch.equal(oa, ob)
    with pytest.raises(ValueError, match="shape"):
        b_env.set_physics_state([0], state)
    a_env.close(), b_env.close()


def test_bad_input_is_a_clear_error(env):
    env.reset()
    with pytest.raises(ValueError, match=r"shape \(4, 18\)"):
        env.step(torch.zeros(4, 17))
    with pytest.raises(ValueError, match="NaN"):
        bad = torch.zeros(4, 18)
        bad[1, 3] = float("nan")
        env.step(bad)
    with pytest.raises(TypeError, match="floating"):
        env.step(torch.zeros(4, 18, dtype=torch.int64))
    with pytest.raises(TypeError, match="torch.Tensor"):
        env.step(np.zeros((4, 18)))
    with pytest.raises(ConfigError, match="did you mean 'coffee/grasp_lift'"):
        mixline.make_env("coffee/grasp_lfit", 2)
    with pytest.raises(ConfigError, match="did you mean 'episode_length'"):
        mixline.make_env("coffee/grasp_lift", 2, episode_lenght=3)
    with pytest.raises(ConfigError, match="num_envs"):
        mixline.make_env("coffee/grasp_lift", 0)
    with pytest.raises(ConfigError, match="episode_length"):
        mixline.make_env("coffee/grasp_lift", 2, episode_length=-1)
    with pytest.raises(ConfigError, match="device"):
        mixline.make_env("coffee/grasp_lift", 2, device="cuda")


@pytest.mark.parametrize("name", ["coffee/insert", "coffee/stir", "coffee/full"])
def test_all_coffee_tasks_share_the_interface(name):
    e = mixline.make_env(name, num_envs=2)
    assert e.reset().shape == (2, 74) and e.action_dim == 18
    e.close()


def test_observation_reuses_the_step_state_only_while_the_worlds_are_unchanged():
    """observe() serves the state evaluate() read this step, never one the worlds have moved on
    from (a step or a state change outside env.step)."""
    env = mixline.make_env("coffee/grasp_lift", num_envs=4, seed=0, num_threads=1)
    env.reset()
    obs, *_ = env.step(torch.zeros(4, 18))
    assert torch.equal(env.task.observe(), obs)

    def fresh():
        env.task._evaluated = (-1, None)  # forget the step's state: read the worlds anew
        return env.task.observe()

    env.task.apply_actions(torch.ones(4, 18))
    env.backend.step()  # the worlds move without an evaluate
    moved = env.task.observe()
    assert not torch.equal(moved, obs)
    assert torch.equal(moved, fresh())
    env.step(torch.zeros(4, 18))
    env.set_physics_state([1], env.get_physics_state([0]))
    after = env.task.observe()
    assert torch.equal(after[1], after[0])
    assert torch.equal(after, fresh())


@pytest.mark.timeout(600)
def test_compiled_step_matches_the_eager_step():
    """env.compiled: torch.compile of the task's scoring and observation gives the eager results
    (float rounding aside) through resets, success checks and the auto gripper."""
    kw = dict(num_envs=8, seed=3, num_threads=1, episode_length=25, gripper="auto", auto_hold=True,
              group_rewards=True)
    import warnings

    from torch._dynamo import utils as dynamo_utils
    from torch._dynamo.utils import counters

    from mixline.tasks.coffee import rewards
    rewards._DEVICE_CONSTANTS.clear()  # as in a fresh process: the compiled env must not rely on an eager one's cache
    comp, eager = (mixline.make_env("coffee/grasp_lift", compiled=True, **kw),
                   mixline.make_env("coffee/grasp_lift", **kw))
    graphs = counters["stats"]["unique_graphs"]
    g = torch.Generator().manual_seed(0)
    dynamo_utils.warn_once_cache.clear()  # dynamo warns once per process: as in a fresh one
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            assert torch.equal(comp.reset(), eager.reset())
            for _ in range(60):  # > 2 episodes: every env resets at least twice
                a = torch.rand(8, 18, generator=g) * 2 - 1
                (o2, r2, te2, tr2, i2), (o1, r1, te1, tr1, i1) = comp.step(a), eager.step(a)  # compiled first
                torch.testing.assert_close(o2, o1, rtol=0, atol=1e-6)
                torch.testing.assert_close(r2, r1, rtol=0, atol=1e-5)
                torch.testing.assert_close(i2["group_reward"], i1["group_reward"], rtol=0, atol=1e-5)
                assert torch.equal(te1, te2) and torch.equal(tr1, tr2) and torch.equal(i1["subgoal"], i2["subgoal"])
        # a user's run shows no warning of dynamo's about the task's code (it once warned on every run)
        assert not [str(w.message) for w in caught if "Dynamo" in str(w.message)]
        comp.task.evaluate()  # outside BatchedEnv.step's no_grad: the same graph
        # scoring and observation in one graph, compiled once: no graph break, no recompilation per step
        assert counters["stats"]["unique_graphs"] == graphs + 1
        # a recipe's process compiles more env configs than dynamo's default limit (8) allows
        assert torch._dynamo.config.recompile_limit >= 64
    finally:
        eager.close()
        comp.close()
