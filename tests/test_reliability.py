"""Physics faults, non-finite updates, SIGKILL mid-run and determinism (issue: reliability)."""
from __future__ import annotations

import json
import math

import pytest
import torch

import mixline
from mixline.algos.ppo import PPO, PPOConfig
from mixline.algos.storage import RolloutStorage
from mixline.train.config import build
from mixline.train.runner import OnPolicyRunner

pytestmark = pytest.mark.timeout(300)


@pytest.fixture(autouse=True)
def _in_tmp(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # MuJoCo appends its warnings to ./MUJOCO_LOG.TXT


def _actions(env, g):
    return torch.rand((env.num_envs, env.action_dim), generator=g) * 2 - 1


def test_nan_worlds_are_reset_counted_and_leave_the_others_untouched():
    env, twin = (mixline.make_env("coffee/grasp_lift", 4, seed=3, num_threads=1) for _ in range(2))
    env.reset(), twin.reset()
    g = torch.Generator().manual_seed(0)
    for t in range(8):
        a = _actions(env, g)
        if t == 5:  # the simulator state of worlds 1 and 3 turns to NaN mid-episode
            for i in (1, 3):
                env.backend.datas[i].qvel[:] = math.nan
        obs, reward, terminated, truncated, info = env.step(a)
        twin_obs, twin_reward, *_ = twin.step(a)
        if t == 5:
            assert info["physics_fault"].tolist() == [False, True, False, True]
            assert terminated[[1, 3]].all() and info["failure/physics_fault"][[1, 3]].all()
            assert (info["episode"]["env_ids"] == torch.tensor([1, 3])).all()
        assert torch.isfinite(obs).all() and torch.isfinite(reward).all()
        assert all(torch.isfinite(v).all() for v in info["reward_terms"].values())
        keep = [0, 2]
        assert torch.equal(obs[keep], twin_obs[keep]) and torch.equal(reward[keep], twin_reward[keep])
    assert env.physics_faults == 2 and twin.physics_faults == 0
    assert torch.equal(env.backend.qpos[[0, 2]], twin.backend.qpos[[0, 2]])
    env.close(), twin.close()


def test_a_world_mujoco_reset_itself_is_caught_on_any_task():
    """MuJoCo resets a diverging world inside mj_step (state finite again, clock back near 0)."""
    env = mixline.make_env("locomotion/ant", 3, seed=0, num_threads=1)
    env.reset()
    for _ in range(3):
        env.step(torch.zeros(3, env.action_dim))
    env.backend.datas[1].qvel[:] = math.nan
    obs, _, terminated, _, info = env.step(torch.zeros(3, env.action_dim))
    assert info["physics_fault"].tolist() == [False, True, False] and terminated[1] and env.physics_faults == 1
    assert torch.isfinite(obs).all()
    env.close()


def test_a_non_finite_observation_is_caught_whatever_the_task_says():
    env = mixline.make_env("coffee/grasp_lift", 3, seed=0, num_threads=1, group_rewards=True)
    env.reset()
    observe, calls = env.task.observe, []

    def broken():  # the step's observation of env 2 is corrupt (the one after its reset is not)
        obs = observe()
        if not calls:
            obs[2, 5] = math.inf
        calls.append(1)
        return obs

    env.task.observe = broken
    obs, reward, terminated, _, info = env.step(torch.zeros(3, env.action_dim))
    assert info["physics_fault"].tolist() == [False, False, True] and terminated[2]
    assert torch.equal(info["final_obs"][2], torch.zeros(env.obs_dim)) and reward[2] == 0
    assert torch.equal(info["group_reward"][2], torch.zeros(2))
    assert torch.isfinite(obs).all() and env.physics_faults == 1
    env.close()


def _smoke_cfg(physics_threads: int = 1, **run):
    return build("coffee/grasp_lift", {"run": {"num_envs": 4, "max_iterations": 3, "seed": 0, **run},
                                       "ppo": {"hidden": [32], "horizon": 8, "epochs": 2, "minibatches": 2},
                                       "env": {"gripper": "auto", "num_threads": physics_threads},
                                       "wait": {"phases": []}})


def test_training_goes_on_through_injected_faults(tmp_path):
    runner = OnPolicyRunner(_smoke_cfg(), tmp_path / "faults", writer=False)
    step, calls = runner.env.step, {"n": 0}

    def faulty_step(actions):
        calls["n"] += 1
        if calls["n"] == 12:  # in the second iteration
            runner.env.backend.datas[0].qpos[:] = math.nan
            runner.env.backend.datas[2].qvel[:] = math.inf
        return step(actions)

    runner.env.step = faulty_step
    assert runner.train() == "max_iterations"
    hist = runner.history
    assert [h["faults/physics"] for h in hist] == [0, 2, 0] and hist[-1]["faults/physics_total"] == 2
    assert all(math.isfinite(h[k]) for h in hist for k in ("loss/value", "loss/policy", "ppo/kl"))
    assert all(torch.isfinite(p).all() for p in runner.model.parameters())
    assert torch.isfinite(runner.model.obs_norm.mean).all() and hist[-1]["faults/skipped_updates_total"] == 0
    runner.close()


def test_a_non_finite_loss_skips_the_update_with_a_warning():
    cfg = PPOConfig(hidden=(8,), epochs=1, minibatches=2)
    torch.manual_seed(0)
    model = cfg.build_model(3, 2)
    st = RolloutStorage(4, 2, 3, 2, "cpu")
    for _ in range(4):
        st.add(obs=torch.randn(2, 3), actions=torch.randn(2, 2), loss_mask=torch.ones(2, 2),
               log_prob=torch.zeros(2, 1), mu=torch.zeros(2, 2), values=torch.zeros(2, 1),
               rewards=torch.full((2, 1), math.nan), dones=torch.zeros(2, dtype=torch.bool))
    ppo = PPO(model, cfg)
    before = [p.detach().clone() for p in model.parameters()]
    adv, ret = ppo.returns(st, torch.zeros(2, 1))
    with pytest.warns(RuntimeWarning, match="non-finite"):
        stats = ppo.update(st, adv, ret, torch.Generator().manual_seed(0))
    assert stats["ppo/skipped_steps"] == 2 and ppo.skipped_steps == 2
    assert all(torch.equal(b, p) for b, p in zip(before, model.parameters()))
    assert not ppo.optimizer.state  # Adam's moments never saw the NaN


def test_same_seed_gives_identical_training_metrics(tmp_path):
    """Also across physics thread counts: each world steps on one thread, whichever it is."""
    records = []
    for k in range(2):
        runner = OnPolicyRunner(_smoke_cfg(physics_threads=1 + k), tmp_path / f"det{k}", writer=False)
        runner.train()
        records.append([{key: v for key, v in h.items() if not key.startswith("perf/") and key != "elapsed_s"}
                        for h in runner.history])
        runner.close()
    assert records[0] == records[1] and len(records[0]) == 3


def test_sigkill_mid_run_resumes_from_the_last_complete_checkpoint(tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time

    from mixline.train import checkpoint
    run_dir = tmp_path / "kill"
    args = [sys.executable, "-m", "mixline", "train", "--preset", "smoke", "--run-dir", str(run_dir), "--quiet",
            "--set", "run.num_envs=2", "--set", "ppo.horizon=4", "--set", "run.checkpoint_every=1"]
    proc = subprocess.Popen(args + ["--set", "run.max_iterations=100000"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    hist = run_dir / "history.jsonl"
    deadline = time.time() + 120
    while time.time() < deadline and (not hist.exists() or len(hist.read_text().splitlines()) < 4):
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)  # no handler runs: whatever was being written is cut off
    proc.communicate(timeout=60)
    assert proc.returncode == -signal.SIGKILL
    saved = checkpoint.load(run_dir)["iteration"]  # the last complete checkpoint loads
    assert saved >= 3
    assert all(p.name.endswith((".pt", ".tmp")) for p in (run_dir / "checkpoints").iterdir())
    target = saved + 2
    done = subprocess.run(args[:4] + ["--run-dir", str(run_dir), "--resume", "--quiet",
                                      "--set", f"run.max_iterations={target}"],
                          capture_output=True, text=True, timeout=180)
    assert done.returncode == 0, done.stderr
    summary = json.loads(done.stdout.strip().splitlines()[-1])
    assert summary["iterations"] == target
    lines = [json.loads(x) for x in hist.read_text().splitlines()]
    assert [h["iteration"] for h in lines] == list(range(1, target + 1))  # continued from the checkpoint
    assert [p.name for p in (run_dir / "checkpoints").iterdir()] == ["latest.pt"]  # a cut-off write is cleared


def test_soak_bench_runs_adversarial_cycles_and_catches_injected_faults(capsys):
    from mixline.cli import main
    rc = main(["bench", "soak", "--tasks", "coffee/grasp_lift,coffee/full", "--num-envs", "2", "--cycles", "3",
               "--steps", "12", "--warmup-cycles", "1", "--json", "--quiet"])
    r = json.loads(capsys.readouterr().out)
    assert rc == 0 and r["passed"]
    for t in r["tasks"]:
        assert t["steps"] == 2 * 3 * 12 and t["nonfinite_escaped"] == 0
        assert t["faults_injected"] == 3 and t["physics_faults"] >= 3 and t["rss_growth"] is not None
    assert main(["bench", "soak", "--tasks", "coffee/nope", "--quiet"]) == 2
    assert "unknown task" in capsys.readouterr().err


def test_a_checkpoint_for_another_observation_size_is_a_clear_error(tmp_path, capsys):
    from mixline.cli import main
    run = tmp_path / "coffee"
    assert main(["train", "--preset", "smoke", "--run-dir", str(run), "--quiet", "--set", "run.num_envs=2",
                 "--set", "run.max_iterations=1", "--set", "ppo.horizon=4"]) == 0
    capsys.readouterr()
    assert main(["eval", str(run), "--task", "locomotion/ant", "--episodes", "1", "--num-envs", "1", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "maps 74 -> 18" in err and "locomotion/ant has obs 105" in err and "Traceback" not in err
