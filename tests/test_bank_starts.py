"""Stage 1 trained partly from states along expert episodes: the bank builder, mixed resets, and
success rates that count home starts only."""
import json

import numpy as np
import pytest
import torch

import mixline
from mixline.cli import main
from mixline.config import ConfigError
from mixline.control.banks import build_trajectory_bank
from mixline.control.expert import CoffeeExpert
from mixline.data.state_bank import StateBank
from mixline.evaluation import run_episodes, save_success_bank


@pytest.fixture(scope="module")
def trajectory_bank(tmp_path_factory):
    path = tmp_path_factory.mktemp("bank") / "along.npz"
    summary = build_trajectory_bank("grasp_lift", path, episodes=2, num_envs=2, seed=5, every=8, gripper="auto")
    return path, summary


def test_trajectory_bank_holds_states_along_successful_expert_episodes(trajectory_bank):
    path, summary = trajectory_bank
    assert summary["success_rate"] == 1.0
    bank = StateBank.load(path)
    # every 8th step of each of the 2 episodes after its start: about length / 8 states each
    expected = 2 * summary["mean_episode_length"] / 8
    assert abs(len(bank) - expected) <= 2, (len(bank), expected)
    env = mixline.make_env("coffee/grasp_lift", num_envs=len(bank), seed=0, gripper="auto")
    env.set_physics_state(range(len(bank)), bank.states)
    st = env.task.state()
    home = mixline.make_env("coffee/grasp_lift", num_envs=1, seed=0, gripper="auto")
    home.reset()
    home_d = home.task.state().grip_distance[0]
    # the states span the episode: hands nearer than at home, and objects in hand and lifted
    assert (st.grip_distance < home_d - 0.02).any(0).all()
    assert (st.held.all(1) & (st.obj_height > 0.05).all(1)).any()
    env.close(), home.close()


def test_near_every_keeps_the_final_approach_denser(tmp_path):
    from mixline.control.banks import in_final_approach

    def approach_share(near_every):
        path = tmp_path / f"b{near_every}.npz"
        build_trajectory_bank("grasp_lift", path, episodes=2, num_envs=2, seed=5, every=8, near_every=near_every,
                              gripper="auto")
        bank = StateBank.load(path)
        env = mixline.make_env("coffee/grasp_lift", num_envs=len(bank), seed=0, gripper="auto")
        env.set_physics_state(range(len(bank)), bank.states)
        st = env.task.state()
        near = in_final_approach(st).any(1)
        env.close()
        return len(bank), int(near.sum())

    (n8, near8), (n1, near1) = approach_share(None), approach_share(1)
    # every approach step kept: about 8x the approach states, the others as before
    assert near1 >= 6 * max(near8, 1), (near8, near1)
    assert n1 - near1 == pytest.approx(n8 - near8, abs=2)
    with pytest.raises(ValueError, match="near_every"):
        build_trajectory_bank("grasp_lift", tmp_path / "x.npz", episodes=1, num_envs=1, seed=5, near_every=0)


def test_fraction_mixes_bank_and_home_starts_and_flags_them(trajectory_bank):
    path, _ = trajectory_bank
    bank = StateBank.load(path)
    env = mixline.make_env("coffee/grasp_lift", num_envs=64, seed=2, gripper="auto", state_bank=str(path),
                           state_bank_fraction=0.5)
    env.reset()
    got = env.get_physics_state(range(64))
    from_bank = np.array([(np.abs(bank.states - row).sum(1) == 0).any() for row in got])
    flags = env.task.bank_start.cpu().numpy()
    np.testing.assert_array_equal(from_bank, flags)  # the flag says exactly which envs began from the bank
    assert 16 <= flags.sum() <= 48  # about half of 64
    home_q = env.task.home_q.cpu().numpy()
    q = env.task.state().q.cpu().numpy()
    assert (np.abs(q[~flags] - home_q)[:, [i for i in range(18) if i % 9 < 7]] <= 0.05 + 1e-9).all()
    _, _, _, _, info = env.step(torch.zeros(64, 18))
    assert torch.equal(info["bank_start"], torch.as_tensor(flags))
    env.close()
    # A task that starts from its bank alone (insert and stir) has no other episodes: no flag, so
    # that learners count its episodes (they once counted none).
    env = mixline.make_env("coffee/grasp_lift", num_envs=4, seed=2, gripper="auto", state_bank=str(path))
    env.reset()
    _, _, _, _, info = env.step(torch.zeros(4, 18))
    assert "bank_start" not in info and bool(env.task.bank_start.all())
    env.close()


def test_fraction_is_validated():
    with pytest.raises(ConfigError, match="state_bank_fraction"):
        mixline.make_env("coffee/grasp_lift", num_envs=1, state_bank_fraction=1.5)


@pytest.fixture(scope="module")
def success_bank(tmp_path_factory):
    """Stage-1 success states: an episode started there succeeds within success_hold_steps."""
    env = mixline.make_env("coffee/grasp_lift", num_envs=2, seed=11, terminate_on_success=True, gripper="auto")
    run = run_episodes(env, CoffeeExpert(env), 2, record_success_states=True)
    assert all(run.success)
    path = tmp_path_factory.mktemp("bank") / "lifted.npz"
    save_success_bank(env, run, path, {"source": "test"})
    env.close()
    return path


def test_training_success_counts_home_starts_only(success_bank, tmp_path, capsys):
    # Half the episodes start lifted and succeed within 10 steps under a near-still policy (std
    # e^-3); from home it never succeeds in 24 steps. Counted together, success would be 44-100%.
    rc = main(["train", "--preset", "smoke", "--quiet", "--run-dir", str(tmp_path / "run"),
               "--set", f"env.state_bank={success_bank}", "--set", "env.state_bank_fraction=0.5",
               "--set", "run.max_iterations=3", "--set", "wait=off", "--set", "env.episode_length=24",
               "--set", "ppo.init_log_std=-3"])
    assert rc == 0
    capsys.readouterr()
    hist = [json.loads(h) for h in (tmp_path / "run" / "history.jsonl").read_text().splitlines()]
    assert sum(h.get("rollout/bank_episodes", 0) for h in hist) >= 8
    assert all(h.get("rollout/success", 0.0) == 0.0 for h in hist)
    assert any("rollout/success" in h for h in hist)  # home-start episodes (time-outs) were counted
    assert hist[-1]["rollout/success_rolling"] == 0.0
    # evaluation starts every episode at the home pose: the bank was a training aid
    assert main(["eval", str(tmp_path / "run"), "--episodes", "2", "--num-envs", "2", "--json", "--quiet"]) == 0
    env_config = json.loads(capsys.readouterr().out)["env_config"]
    assert "state_bank" not in env_config and "state_bank_fraction" not in env_config


def test_train_bank_from_expert_on_grasp_lift_needs_a_fraction(tmp_path, capsys):
    assert main(["train", "--preset", "smoke", "--bank-from", "expert", "--run-dir", str(tmp_path / "x")]) == 2
    assert "state_bank_fraction" in capsys.readouterr().err


def test_train_builds_its_bank_with_the_final_approach_dense(tmp_path, capsys):
    # the default of `mixline train` (what the cpu preset trains with); --bank-near-every 0 turns it off
    for flag, dense in ((None, True), ("0", False)):
        run = tmp_path / f"run-{flag}"
        extra = ["--bank-near-every", flag] if flag else []
        assert main(["train", "--preset", "smoke", "--quiet", "--run-dir", str(run), "--bank-episodes", "2",
                     "--set", "env.state_bank_fraction=0.5", "--set", "run.max_iterations=1", *extra]) == 0
        source = StateBank.load(run / "start_bank.npz").info["source"]
        assert ("every 1 within" in source) is dense, source
    capsys.readouterr()
