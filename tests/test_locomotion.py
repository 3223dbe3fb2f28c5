"""locomotion/ant and locomotion/humanoid against Gymnasium's Ant-v5 and Humanoid-v5 from identical
states: observations, rewards (per term) and terminations."""
from __future__ import annotations

import gymnasium as gym
import mujoco
import numpy as np
import pytest
import torch

import mixline

pytestmark = pytest.mark.timeout(300)


@pytest.fixture(autouse=True)
def _in_tmp(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)


@pytest.mark.parametrize("task,gym_id", [("locomotion/ant", "Ant-v5"), ("locomotion/humanoid", "Humanoid-v5")])
def test_matches_gymnasium_v5_from_identical_states(task, gym_id):
    env = mixline.make_env(task, 3, seed=1, num_threads=1)
    env.reset()
    ref = gym.make(gym_id).unwrapped
    ref.reset(seed=0)
    m, d = ref.model, ref.data
    task_ = env.task
    g = torch.Generator().manual_seed(2)
    compared = terminations = 0
    for episode in range(3):
        obs = env.reset() if episode else env.last_obs
        mujoco.mj_resetData(m, d)  # world 0's state in Gymnasium's env, warm start included
        d.qpos[:], d.qvel[:] = env.backend.qpos[0].numpy(), env.backend.qvel[0].numpy()
        mujoco.mj_forward(m, d)
        assert np.allclose(obs[0].numpy(), ref._get_obs(), atol=1e-5)
        for t in range(300):
            a = torch.rand((3, env.action_dim), generator=g) * 2 - 1
            obs, reward, terminated, truncated, info = env.step(a)
            gym_action = (task_.ctrl_mid + task_.ctrl_half * a[0].double()).numpy()
            r_obs, r_reward, r_term, _, r_info = ref.step(gym_action)
            assert bool(terminated[0]) == r_term, (episode, t)
            assert float(reward[0]) == pytest.approx(r_reward, rel=1e-4, abs=1e-4), (episode, t)
            terms = info["reward_terms"]
            for ours, theirs in (("forward", "reward_forward"), ("healthy", "reward_survive"), ("ctrl", "reward_ctrl"),
                                 ("contact", "reward_contact")):
                assert float(terms[ours][0]) == pytest.approx(r_info[theirs], rel=1e-5, abs=1e-6), (ours, t)
            compared += 1
            if r_term:
                terminations += 1
                break
            assert np.allclose(obs[0].numpy(), r_obs, rtol=1e-4, atol=1e-4), (episode, t)
    assert compared >= 30 and (task == "locomotion/ant" or terminations >= 1)
    env.close()
    ref.close()


def test_actions_map_onto_the_ctrlrange_and_time_limit_truncates():
    env = mixline.make_env("locomotion/humanoid", 2, seed=0, num_threads=1, episode_length=5,
                           terminate_when_unhealthy=False)
    env.reset()
    for _ in range(4):
        _, _, terminated, truncated, _ = env.step(torch.ones(2, env.action_dim))
        assert not truncated.any()
    assert torch.allclose(env.backend.ctrl, torch.as_tensor(env.mj_model.actuator_ctrlrange[:, 1]).expand(2, -1))
    _, _, terminated, truncated, _ = env.step(-torch.ones(2, env.action_dim))
    assert truncated.all() and not terminated.any()  # the 5-step limit is a time-out, not a failure
    env.close()


def test_train_and_eval_commands_run_on_locomotion(tmp_path, capsys):
    import json

    from mixline.cli import main
    run = tmp_path / "ant"
    assert main(["train", "--task", "locomotion/ant", "--preset", "smoke", "--run-dir", str(run), "--quiet",
                 "--set", "run.num_envs=2", "--set", "run.max_iterations=2", "--set", "ppo.horizon=4"]) == 0
    capsys.readouterr()
    assert main(["eval", str(run), "--episodes", "2", "--num-envs", "2", "--json", "--quiet",
                 "--set", "env.episode_length=10", "--threads", "1"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["task"] == "locomotion/ant" and r["episodes"] == 2 and r["stage_success"] == {}
    assert set(r["reward_term_means"]) == {"forward", "healthy", "ctrl", "contact"}
