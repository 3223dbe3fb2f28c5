"""Episode recording from a batched env, the Minari dataset (read back by Minari itself) and the
D4RL-style flat view."""
from __future__ import annotations

import numpy as np
import pytest
import torch

import mixline
from mixline.config import ConfigError
from mixline.data.dataset import dataset_meta, load_flat, open_dataset, write_dataset
from mixline.data.recorder import EpisodeRecorder

pytestmark = pytest.mark.timeout(300)


@pytest.fixture(autouse=True)
def _in_tmp(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)


def _record(num_envs=3, steps=25, episode_length=7):
    env = mixline.make_env("coffee/full", num_envs, seed=5, episode_length=episode_length, num_threads=1)
    rec = EpisodeRecorder(num_envs, env.obs_dim, env.action_dim, episode_length, seed=5)
    obs = env.reset()
    rec.start(obs)
    g = torch.Generator().manual_seed(0)
    stream, episodes = [], []
    for _ in range(steps):
        a = torch.rand((num_envs, env.action_dim), generator=g) * 2 - 1
        nxt, r, term, trunc, info = env.step(a)
        stream.append((obs.clone(), a.clone(), r.clone(), info.get("final_obs"), info["done"].clone(), nxt.clone()))
        episodes += rec.add(a, r, term, trunc, info, nxt)
        obs = nxt
    env.close()
    return env, stream, episodes


def test_recorder_cuts_whole_episodes_with_aligned_observations():
    env, stream, episodes = _record()
    assert len(episodes) == 3 * (25 // 7)  # every env timed out 3 times
    for ep in episodes:
        assert len(ep) == 7 and ep.observations.shape == (8, env.obs_dim) and ep.truncations[-1]
        assert not ep.truncations[:-1].any() and not ep.terminations.any()
    # env 1's second episode is steps 7..13 of the stream; its last observation is the final one
    ep = [e for e in episodes if e.env_id == 1][1]
    for t in range(7):
        obs, a, r, *_ = stream[7 + t]
        assert np.array_equal(ep.observations[t], obs[1].numpy()) and np.array_equal(ep.actions[t], a[1].numpy())
        assert ep.rewards[t] == pytest.approx(float(r[1]))
    final = stream[13][3]
    assert np.array_equal(ep.observations[7], final[1].numpy())
    assert not np.array_equal(ep.observations[7], stream[13][5][1].numpy())  # not the reset observation


def test_dataset_round_trips_through_minari_and_the_flat_view(tmp_path, monkeypatch):
    import minari
    env, _, episodes = _record()
    root = tmp_path / "datasets"
    path = write_dataset(root / "mixline/coffee-full/random-v0", "mixline/coffee-full/random-v0", episodes,
                         "coffee/full", {"episode_length": 7}, env.obs_dim, env.action_dim, ["random"],
                         meta={"note": "test"})
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    ds = minari.load_dataset("mixline/coffee-full/random-v0")  # Minari itself reads it
    assert ds.total_episodes == len(episodes) and ds.total_steps == sum(len(e) for e in episodes)
    first = next(iter(ds.iterate_episodes()))
    assert np.array_equal(first.observations, episodes[0].observations)
    assert ds.observation_space.shape == (74,) and ds.action_space.shape == (18,)
    meta = dataset_meta(ds)
    assert meta["task"] == "coffee/full" and meta["sources"] == ["random"] and meta["seeds"] == [5]
    assert meta["env_config"] == {"episode_length": 7} and meta["meta"] == {"note": "test"}
    rebuilt = ds.recover_environment().unwrapped  # Minari rebuilds the recorded task with its config
    assert rebuilt.task_name == "coffee/full" and rebuilt.batched.episode_length == 7
    rebuilt.close()
    flat = load_flat(path, obs_dim=74, action_dim=18)
    n = sum(len(e) for e in episodes)
    assert flat["observations"].shape == (n, 74) and flat["next_observations"].shape == (n, 74)
    # N+1 alignment: within an episode next_observations[i] == observations[i + 1]
    same = flat["episode"][1:] == flat["episode"][:-1]
    assert np.array_equal(flat["next_observations"][:-1][same], flat["observations"][1:][same])
    assert flat["timeouts"].sum() == len(episodes) and not flat["terminals"].any()
    with pytest.raises(ConfigError, match="already exists"):
        write_dataset(path, "mixline/coffee-full/random-v0", episodes, "coffee/full", {}, 74, 18, ["random"])
    with pytest.raises(ConfigError, match="shape"):
        load_flat(path, obs_dim=10)


def test_missing_and_truncated_datasets_are_clear_errors(tmp_path):
    env, _, episodes = _record(num_envs=2, steps=8)
    path = write_dataset(tmp_path / "d", "mixline/t/d-v0", episodes, "coffee/full", {}, 74, 18, ["random"])
    with pytest.raises(ConfigError, match="no dataset"):
        open_dataset(tmp_path / "nothing")
    main = path / "data" / "main_data.hdf5"
    main.write_bytes(main.read_bytes()[: main.stat().st_size // 3])
    with pytest.raises(ConfigError, match="truncated or corrupt"):
        load_flat(path)
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temp folders left


class _Const:
    def __init__(self, env, value):
        self.env, self.value = env, value

    def act(self):
        return torch.full((self.env.num_envs, self.env.action_dim), self.value)


def test_stage_chain_hands_each_env_to_its_stage_policy():
    from mixline.data.collect import Mixed, StageChain
    env = mixline.make_env("coffee/full", 4, seed=0, num_threads=1)
    env.reset()
    chain = StageChain(env, [_Const(env, 0.1), _Const(env, 0.2), _Const(env, 0.3)])
    env.task.progress.stage_reached = torch.tensor([0, 1, 2, 3])  # 3 = done: the stir policy keeps acting
    assert torch.allclose(chain.act()[:, 0], torch.tensor([0.1, 0.2, 0.3, 0.3]))
    assert chain.source().tolist() == [1, 2, 3, 3]
    mixed = Mixed(env, _Const(env, -1.0), chain, num_expert=1)
    assert torch.allclose(mixed.act()[:, 0], torch.tensor([-1.0, 0.2, 0.3, 0.3]))
    assert mixed.source().tolist() == [0, 2, 3, 3]
    env.close()


def test_version_mix_shares_the_envs_evenly_among_the_versions():
    from mixline.data.collect import VersionMix
    env = mixline.make_env("coffee/full", 6, seed=0, num_threads=1)
    mix = VersionMix(env, [_Const(env, 0.1), _Const(env, 0.2), _Const(env, 0.3)], seed=5)
    assert mix.assignment_counts() == [2, 2, 2]
    assert torch.allclose(mix.act()[:, 0], torch.tensor([0.1, 0.2, 0.3])[mix.version])
    again, other = (VersionMix(env, mix.actors, seed=k).version for k in (5, 6))
    assert torch.equal(again, mix.version) and not torch.equal(other, mix.version)  # seeded order
    assert VersionMix(env, [_Const(env, 0.4)], seed=0).act()[:, 0].eq(0.4).all()
    env.close()


def test_collect_command_writes_a_minari_dataset(tmp_path, capsys):
    import json

    from mixline.cli import main
    out = tmp_path / "ds"
    rc = main(["collect", "--source", "expert", "--episodes", "4", "--num-envs", "2", "--seed", "1", "--out", str(out),
               "--set", "env.episode_length=30", "--threads", "1", "--json", "--quiet"])
    assert rc == 0
    r = json.loads(capsys.readouterr().out)
    assert r["episodes"] == 4 and r["transitions"] == 4 * 30
    # the JSON names what made it: the command line, the code version and the machine
    assert r["command"].startswith("mixline collect --source expert") and "git_commit" in r["provenance"]
    assert r["provenance"]["cpus"] >= 1
    flat = load_flat(out, obs_dim=74, action_dim=18)
    assert len(flat["actions"]) == 120 and (flat["source"] == 0).all() and flat["timeouts"].sum() == 4
    meta = dataset_meta(open_dataset(out))
    assert meta["sources"] == ["expert"] and meta["meta"]["seed"] == 1 and meta["env_config"]["episode_length"] == 30
    assert main(["collect", "--source", "policies", "--out", str(tmp_path / "x")]) == 2
    assert "--policy for every stage" in capsys.readouterr().err
    assert main(["collect", "--source", "expert", "--out", str(out), "--episodes", "2", "--num-envs", "2",
                 "--set", "env.episode_length=5", "--quiet"]) == 2
    assert "already exists" in capsys.readouterr().err


def test_collect_chains_trained_policies_mixed_with_the_expert(tmp_path, capsys):
    import json

    from mixline.cli import main
    run = tmp_path / "pol"
    assert main(["train", "--preset", "smoke", "--run-dir", str(run), "--quiet", "--set", "run.num_envs=2",
                 "--set", "run.max_iterations=1", "--set", "ppo.horizon=4",
                 "--set", "run.eval_every=1", "--set", "run.eval_episodes=2"]) == 0
    capsys.readouterr()
    pols = [x for s in ("grasp_lift", "insert", "stir") for x in ("--policy", f"{s}={run}")]
    out = tmp_path / "mixed"
    assert main(["collect", "--source", "mixed", *pols, "--expert-fraction", "0.5", "--episodes", "4",
                 "--num-envs", "2", "--out", str(out), "--set", "env.episode_length=20", "--threads", "1",
                 "--json", "--quiet"]) == 0
    r = json.loads(capsys.readouterr().out)
    flat = load_flat(out)
    assert r["episodes"] == 4 and set(np.unique(flat["source"])) >= {0, 1}  # expert env and grasp_lift policy env
    meta = dataset_meta(open_dataset(out))
    assert meta["sources"] == ["policy:grasp_lift", "policy:insert", "policy:stir", "expert"]
    assert meta["env_config"]["gripper"] == "auto"  # the policies' training config
    # two versions of the stir policy (the run folder and its held-out snapshot): half the envs each
    snap = sorted((run / "checkpoints" / "heldout").glob("iter_*.pt"))
    two = [*pols[:-1], f"stir={run},{snap[-1]}"]
    assert main(["collect", "--source", "policies", *two, "--episodes", "2", "--num-envs", "2",
                 "--out", str(tmp_path / "two"), "--set", "env.episode_length=10", "--threads", "1",
                 "--json", "--quiet"]) == 0
    capsys.readouterr()
    meta = dataset_meta(open_dataset(tmp_path / "two"))["meta"]
    assert meta["policies"]["stir"] == [str(run), str(snap[-1])] and meta["policy_versions"]["stir"] == [1, 1]
    assert main(["collect", "--source", "policies", *pols[:-1], "stir=", "--out", str(tmp_path / "bad")]) == 2


def test_shipped_stage_policies_chained_solve_the_full_task(tmp_path):
    # Regression for the whole chain: stage k+1's shipped policy takes over at stage k's success.
    import json
    from pathlib import Path

    from mixline.cli import main
    ROOT = Path(__file__).resolve().parents[1]
    out = tmp_path / "ds"
    pols = [x for s in ("grasp_lift", "insert", "stir")
            for x in ("--policy", f"{s}={ROOT}/checkpoints/{s}/policy_checkpoint.pt")]
    assert main(["collect", "--source", "policies", *pols, "--episodes", "8", "--num-envs", "8", "--seed", "5",
                 "--out", str(out), "--json", "--quiet", "--threads", "1"]) == 0
    meta = json.loads((out / "data" / "metadata.json").read_text())
    assert meta["total_episodes"] == 8
    from mixline.data.dataset import load_flat
    flat = load_flat(out)
    finished = flat["success"][np.r_[np.flatnonzero(np.diff(flat["episode"])), len(flat["episode"]) - 1]]
    assert finished.sum() >= 6, f"chained shipped policies solved only {finished.sum()}/8 episodes"


def test_policy_noise_is_seeded_and_bounded():
    from pathlib import Path

    import mixline
    from mixline.train.actor import LoadedPolicy
    root = Path(__file__).resolve().parents[1] / "checkpoints"
    lp = LoadedPolicy(root / "grasp_lift" / "policy_checkpoint.pt")
    env = mixline.make_env("coffee/grasp_lift", num_envs=4, seed=0, gripper="auto", auto_hold=True)
    env.reset(0)
    clean = lp.actor(env).act()
    noisy = [lp.actor(env, noise_scale=1.0, generator=torch.Generator().manual_seed(3)).act() for _ in range(2)]
    assert torch.equal(noisy[0], noisy[1])  # same generator seed, same noise
    assert not torch.allclose(noisy[0], clean) and noisy[0].abs().max() <= 1.0
    resid = (noisy[0] - clean)[clean.abs() < 0.5]  # unclipped entries: noise of the policy's own scale
    assert 0.1 < resid.std().item() < 0.6
    env.close()


def test_stage_chain_switch_delay_keeps_the_finished_stages_policy_on_for_d_steps():
    from mixline.data.collect import StageChain
    env = mixline.make_env("coffee/full", 2, seed=0, num_threads=1)
    env.reset()
    chain = StageChain(env, [_Const(env, 0.1), _Const(env, 0.2), _Const(env, 0.3)], switch_delay=2)
    prog = env.task.progress
    seen = []
    for stage in ([0, 0], [1, 0], [1, 0], [1, 1], [1, 0], [2, 0]):  # env 1: stage 1, then a reset to 0
        prog.stage_reached = torch.tensor(stage)
        seen.append([round(x, 1) for x in chain.act()[:, 0].tolist()])
        assert chain.source().tolist() == [round(v * 10) for v in seen[-1]]
    assert [s[0] for s in seen] == [0.1, 0.1, 0.1, 0.2, 0.2, 0.2]  # 2 steps of stage 0's policy past success
    assert [s[1] for s in seen] == [0.1, 0.1, 0.1, 0.1, 0.1, 0.1]  # after the reset: stage 0's at once
    with pytest.raises(ValueError, match="switch_delay"):
        StageChain(env, [_Const(env, 0.1)] * 3, switch_delay=-1)
    env.close()
