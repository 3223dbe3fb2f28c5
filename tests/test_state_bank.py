"""State banks: round trip through a file into another stage's resets, and clear errors."""
import json

import numpy as np
import pytest
import torch

import mixline
from mixline.config import ConfigError
from mixline.data.state_bank import StateBank


class _Payload:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (open, (str(self.marker), "w"))


@pytest.fixture(scope="module")
def bank_file(tmp_path_factory):
    env = mixline.make_env("coffee/grasp_lift", num_envs=3, seed=4)
    env.reset()
    g = torch.Generator().manual_seed(0)
    for _ in range(15):
        env.step(torch.rand(3, 18, generator=g) * 0.6 - 0.3)
    path = tmp_path_factory.mktemp("bank") / "stage1_end.npz"
    StateBank.from_env(env, [0, 2], info={"source": "test"}).save(path)
    states, targets = env.get_physics_state([0, 2]), env.task.targets[[0, 2]].clone()
    env.close()
    return path, states, targets


def test_bank_round_trip_becomes_the_reset_distribution(bank_file):
    path, states, targets = bank_file
    bank = StateBank.load(path)
    assert len(bank) == 2 and bank.info == {"source": "test"}
    np.testing.assert_array_equal(bank.states, states)
    env = mixline.make_env("coffee/insert", num_envs=4, seed=1, state_bank=str(path))
    env.reset()
    got = env.get_physics_state(range(4))
    for row, tgt in zip(got, env.task.targets):
        k = int(np.argmin(np.abs(states - row).sum(1)))
        np.testing.assert_array_equal(row, states[k])  # every env starts exactly at a saved state
        assert torch.equal(tgt, targets[k])
    obs, *_ = env.step(torch.zeros(4, 18))
    assert torch.isfinite(obs).all()
    env.close()


def test_bank_sampling_is_seeded(bank_file):
    path = str(bank_file[0])
    a = mixline.make_env("coffee/insert", num_envs=6, seed=3, state_bank=path)
    b = mixline.make_env("coffee/insert", num_envs=6, seed=3, state_bank=path)
    a.reset(), b.reset()
    np.testing.assert_array_equal(a.get_physics_state(range(6)), b.get_physics_state(range(6)))


def test_bank_for_another_model_is_refused(bank_file, tmp_path):
    path = bank_file[0]
    bank = StateBank.load(path)
    other = StateBank(bank.states, bank.targets, {**bank.signature, "joints_sha1": "0" * 40})
    other.save(tmp_path / "other.npz")
    with pytest.raises(ConfigError, match="another model"):
        mixline.make_env("coffee/insert", num_envs=2, state_bank=str(tmp_path / "other.npz"))
    with pytest.raises(ConfigError, match="values, the model's state has"):
        StateBank(bank.states[:, :-1], bank.targets, bank.signature)


def test_missing_truncated_and_pickled_banks_are_clear_errors(bank_file, tmp_path):
    with pytest.raises(ConfigError, match="no such file"):
        StateBank.load(tmp_path / "nope.npz")
    data = bank_file[0].read_bytes()
    (tmp_path / "cut.npz").write_bytes(data[: len(data) // 2])
    with pytest.raises(ConfigError, match="truncated"):
        StateBank.load(tmp_path / "cut.npz")
    # A pickled object whose unpickling would run code: refused without being unpickled.
    marker = tmp_path / "pwned"
    with open(tmp_path / "evil.npz", "wb") as f:
        np.savez(f, states=np.array([_Payload(marker)], dtype=object), targets=np.zeros((1, 18)),
                 meta=np.array(json.dumps({"format": "mixline.state_bank/1"})))
    with pytest.raises(ConfigError, match="truncated or not a state bank"):
        StateBank.load(tmp_path / "evil.npz")
    assert not marker.exists()


def test_save_is_atomic_no_temp_files_left(bank_file):
    folder = bank_file[0].parent
    assert [p.name for p in folder.iterdir()] == ["stage1_end.npz"]
