"""Gymnasium adapters (`mixline.envs.gym`): API conformance, registration, seeding, auto-reset."""
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from mixline.envs.gym import GYM_IDS, MixlineEnv, MixlineVectorEnv, register_gym_envs
from mixline.tasks.coffee import OBS_LAYOUT

TASK = "coffee/grasp_lift"
QD = slice(*OBS_LAYOUT["spoon_arm_qd"])  # exactly zero right after a reset, nonzero once moving


def rollout(env: MixlineEnv, seed: int, steps: int = 20) -> np.ndarray:
    env.action_space.seed(seed)
    obs = [env.reset(seed=seed)[0]]
    obs += [env.step(env.action_space.sample())[0] for _ in range(steps)]
    return np.stack(obs)


def test_check_env_passes():
    env = MixlineEnv(TASK)
    check_env(env.unwrapped, skip_render_check=True)
    env.close()


def test_check_env_with_rendering():
    from mixline.sim.render import RenderUnavailable

    env = gym.make("mixline/CoffeeGraspLift-v0", render_mode="rgb_array")
    env.reset(seed=0)
    try:
        frame = env.render()
    except RenderUnavailable as err:
        pytest.skip(f"no offscreen GL: {err}")
    assert frame.shape == (480, 640, 3) and frame.dtype == np.uint8
    assert env.metadata["render_fps"] == pytest.approx(60.0)
    check_env(env.unwrapped)  # also builds the env per declared render mode through its spec
    env.close()


def test_vector_render():
    from mixline.sim.render import RenderUnavailable

    envs = MixlineVectorEnv(TASK, num_envs=2, render_mode="rgb_array")
    envs.reset(seed=0)
    try:
        frames = envs.render()
    except RenderUnavailable as err:
        pytest.skip(f"no offscreen GL: {err}")
    assert len(frames) == 2 and all(f.shape == (480, 640, 3) for f in frames)
    assert not np.array_equal(*frames)  # different reset noise per env
    envs.close()


def test_spaces():
    env = MixlineEnv(TASK)
    assert env.observation_space == gym.spaces.Box(-5.0, 5.0, (74,), np.float32)
    assert env.action_space == gym.spaces.Box(-1.0, 1.0, (18,), np.float32)
    with pytest.raises(ValueError, match="render_mode"):
        MixlineEnv(TASK, render_mode="human")


def test_registration_and_make():
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a second call must not warn about overriding ids
        register_gym_envs()
    assert set(GYM_IDS) <= set(gym.registry)
    env = gym.make("mixline/CoffeeGraspLift-v0", episode_length=50)
    obs, info = env.reset(seed=1)
    assert obs.shape == (74,) and obs.dtype == np.float32 and info == {}
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert obs in env.observation_space
    assert type(reward) is float and type(terminated) is bool and type(truncated) is bool
    assert type(info["success"]) is bool and isinstance(info["reward_terms"], dict)
    assert env.unwrapped.batched.task.cfg.episode_length == 50  # kwargs reach make_env
    env.close()


def test_seeding_reproducible():
    env = MixlineEnv(TASK)
    a, b, c = rollout(env, 3), rollout(env, 3), rollout(env, 4)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    env.close()


def test_single_env_episode_end_requires_reset():
    env = MixlineEnv(TASK, episode_length=3)
    with pytest.raises(gym.error.ResetNeeded):  # never reset
        env.step(env.action_space.sample())
    env.reset(seed=0)
    for _ in range(2):
        assert env.step(env.action_space.sample())[3] is False
    last_obs, _, terminated, truncated, _ = env.step(env.action_space.sample())
    assert truncated and not terminated
    assert np.abs(last_obs[QD]).max() > 0  # the true last observation, not the auto-reset one
    with pytest.raises(gym.error.ResetNeeded):
        env.step(env.action_space.sample())
    env.reset()
    env.step(env.action_space.sample())
    env.close()


def test_wrong_action_shape_raises():
    env = MixlineEnv(TASK)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"\(18,\)"):
        env.step(np.zeros(17, dtype=np.float32))
    with pytest.raises(ValueError, match=r"\(18,\)"):
        env.step(np.zeros((1, 18), dtype=np.float32))
    env.step(np.zeros(18))  # still usable; float64 is accepted
    env.close()
    venv = MixlineVectorEnv(TASK, num_envs=2)
    venv.reset(seed=0)
    with pytest.raises(ValueError, match=r"\(2, 18\)"):
        venv.step(np.zeros((3, 18), dtype=np.float32))
    venv.close()


def test_make_vec_shapes():
    envs = gym.make_vec("mixline/CoffeeGraspLift-v0", num_envs=3, vectorization_mode="vector_entry_point")
    assert isinstance(envs.unwrapped, MixlineVectorEnv)
    assert envs.metadata["autoreset_mode"] is gym.vector.AutoresetMode.SAME_STEP
    assert envs.single_observation_space.shape == (74,) and envs.observation_space.shape == (3, 74)
    assert envs.action_space.shape == (3, 18)
    obs, info = envs.reset(seed=0)
    assert obs.shape == (3, 74) and obs.dtype == np.float32 and obs in envs.observation_space
    envs.action_space.seed(0)
    obs, reward, terminated, truncated, info = envs.step(envs.action_space.sample())
    assert obs.shape == (3, 74) and obs.dtype == np.float32
    assert reward.shape == terminated.shape == truncated.shape == (3,)
    assert terminated.dtype == truncated.dtype == np.bool_
    assert info["success"].shape == (3,) and "final_obs" not in info
    envs.close()


def test_vector_truncation_final_obs():
    envs = MixlineVectorEnv(TASK, num_envs=2, episode_length=5)
    envs.reset(seed=0)
    envs.action_space.seed(0)
    for _ in range(4):
        _, _, terminated, truncated, info = envs.step(envs.action_space.sample())
        assert not truncated.any() and "final_obs" not in info
    obs, _, terminated, truncated, info = envs.step(envs.action_space.sample())
    assert truncated.all() and not terminated.any()
    assert info["_final_obs"].all() and info["_final_info"].all()
    assert info["final_obs"].dtype == object and info["final_info"]["success"].shape == (2,)
    for i in range(2):
        assert info["final_obs"][i].shape == (74,) and info["final_obs"][i].dtype == np.float32
        assert not np.array_equal(info["final_obs"][i], obs[i])
        assert np.abs(info["final_obs"][i][QD]).max() > 0 and not obs[i][QD].any()  # obs: next episode's first
    envs.close()


def test_vector_final_obs_matches_single_env():
    """Same seed and actions: the vector env's final_obs is the single env's last observation."""
    vec, single = MixlineVectorEnv(TASK, num_envs=1, episode_length=5), MixlineEnv(TASK, episode_length=5)
    vec.reset(seed=7)
    single.reset(seed=7)
    for a in np.random.default_rng(0).uniform(-1, 1, (5, 18)).astype(np.float32):
        vec_out, single_out = vec.step(a[None]), single.step(a)
    assert vec_out[3][0] and single_out[3]
    np.testing.assert_array_equal(vec_out[4]["final_obs"][0], single_out[0])
    vec.close()
    single.close()


def test_vector_record_episode_statistics():
    envs = gym.wrappers.vector.RecordEpisodeStatistics(MixlineVectorEnv(TASK, num_envs=2, episode_length=3))
    envs.reset(seed=0)
    for _ in range(3):
        *_, info = envs.step(envs.action_space.sample())
    assert info["_episode"].all() and (info["episode"]["l"] == 3).all()
    envs.close()
