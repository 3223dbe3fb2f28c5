"""Warm start by behaviour cloning of the scripted expert: it fits the actor to the expert's
actions (and nothing else), is reproducible from the run seed, and is configured like any section."""
from __future__ import annotations

import pytest
import torch

from mixline.config import ConfigError
from mixline.train.config import make_config
from mixline.train.runner import OnPolicyRunner
from mixline.train.warm_start import DEMO_SEED_OFFSET, WarmStartConfig, demo_env_config, fit_actor

SMOKE = ["run.num_envs=4", "ppo.horizon=8", "run.checkpoint_every=100", "wait=off", "ppo.shared=false",
         "ppo.actor_per_arm=true"]
WARM = ["warm_start.episodes=4", "warm_start.num_envs=4", "warm_start.epochs=25", "warm_start.batch=128",
        "warm_start.noise=0.3"]


def _runner(tmp_path, name, sets):
    cfg = make_config("coffee/grasp_lift", "smoke", [*SMOKE, *sets])
    return OnPolicyRunner(cfg, tmp_path / name, writer=False)


def _critic_and_std(model) -> dict:
    return {k: v.clone() for k, v in model.state_dict().items() if k.startswith(("critic.", "log_std"))}


def test_fit_actor_learns_the_labels_and_leaves_critic_and_std(tmp_path):
    r = _runner(tmp_path, "fit", ["run.max_iterations=1"])
    try:
        g = torch.Generator().manual_seed(0)
        obs = torch.randn(2048, r.env.obs_dim, generator=g)
        actions = torch.tanh(obs[:, : r.env.action_dim] * 0.7)  # a smooth function of the observation
        before = _critic_and_std(r.model)
        err0 = (r.model(obs) - actions).square().mean().item()
        stats = fit_actor(r.model, obs, actions, WarmStartConfig(epochs=30, batch=256), seed=1)
        err1 = (r.model(obs) - actions).square().mean().item()
        assert err1 < 0.2 * err0, (err0, err1)
        assert stats["mse_last"] < stats["mse_first"]
        for k, v in before.items():  # only the actor changed
            assert torch.equal(v, r.model.state_dict()[k]), k
        assert torch.allclose(r.model.obs_norm.mean, obs.mean(0).to(r.model.obs_norm.mean.dtype), atol=0.05)
    finally:
        r.close()


def test_clone_expert_is_reproducible_and_fits_the_expert(tmp_path):
    """Two runners with the same seed clone to the same parameters, and the clone fits the expert's
    labels: its error on the demonstrations falls below half of its first epoch's. (How well a clone
    does on fresh starts is the recipe's `warm_start.heldout_success`; from 4 demonstrations it is
    not a stable test: on the 70 N grasp such a clone was further from the expert's actions on 4
    clean episodes than the random policy.)"""
    runners = [_runner(tmp_path, f"r{i}", ["run.max_iterations=1", *WARM]) for i in range(2)]
    try:
        cfg = runners[0].cfg
        info = [r.clone_expert() for r in runners]
        assert info[0]["seed"] == cfg.run.seed + DEMO_SEED_OFFSET and info[0]["episodes"] == 4
        assert info[0]["samples"] == info[1]["samples"] > 100 and info[0]["mse_last"] == info[1]["mse_last"]
        for k, v in runners[0].model.state_dict().items():
            assert torch.equal(v, runners[1].model.state_dict()[k]), k
        assert info[0]["mse_last"] < 0.5 * info[0]["mse_first"], info[0]
        assert runners[0].elapsed_s >= info[0]["wall_s"] > 0  # the stage's wall-clock counts it
        runners[0].train()
        with pytest.raises(RuntimeError, match="before the first iteration"):
            runners[0].clone_expert()
    finally:
        for r in runners:
            r.close()


def test_demo_env_uses_the_tasks_own_starts():
    kw = {"state_bank": "along.npz", "state_bank_fraction": 0.5, "compiled": True, "w_lift": 10.0}
    assert demo_env_config("coffee/grasp_lift", kw) == {"w_lift": 10.0, "terminate_on_success": True,
                                                        "truncate_on_success": False}
    assert demo_env_config("coffee/insert", kw)["state_bank"] == "along.npz"


def test_warm_start_config_errors():
    with pytest.raises(ConfigError, match="warm_start.episodes"):
        make_config("coffee/grasp_lift", "smoke", ["warm_start.episodes=-1"])
    with pytest.raises(ConfigError, match="warm_start.noise"):
        make_config("coffee/grasp_lift", "smoke", ["warm_start.noise=-0.1"])
    cfg = make_config("coffee/grasp_lift", "cpu", ["warm_start.noise=0.1"])
    assert cfg.warm_start.episodes == 512 and cfg.warm_start.noise == 0.1
    assert make_config("coffee/grasp_lift", "smoke", []).warm_start.episodes == 0  # off unless a preset asks


def test_warm_start_needs_an_expert(tmp_path):
    cfg = make_config("locomotion/ant", "smoke", ["run.num_envs=2", "warm_start.episodes=2"])
    r = OnPolicyRunner(cfg, tmp_path / "ant", writer=False)
    try:
        with pytest.raises(ConfigError, match="scripted expert"):
            r.clone_expert()
    finally:
        r.close()


def test_after_a_warm_start_the_critic_learns_alone_first(tmp_path):
    """warm_start.critic_iterations: those first iterations leave the actor and log-std bit for bit
    (and an adaptive learning rate where it was); the critic moves; then the actor learns too. The
    observation normalizer stays as the clone was fitted."""
    r = _runner(tmp_path, "critic", ["run.max_iterations=3", *WARM, "warm_start.critic_iterations=2",
                                     "ppo.lr_schedule=adaptive", "run.eval_every=100", "run.eval_episodes=2",
                                     "env.episode_length=30"])
    try:
        info = r.clone_expert()
        assert 0.0 <= info["heldout_success"] <= 1.0 and r.best["success"] < 0  # recorded, selects nothing
        actor = {k: v.clone() for k, v in r.model.state_dict().items() if k.startswith(("actors.", "log_std"))}
        critic = {k: v.clone() for k, v in r.model.state_dict().items() if k.startswith("critic.")}
        lr = r.ppo.lr
        norm = {k: v.clone() for k, v in r.model.obs_norm.state_dict().items()}
        for _ in range(2):
            r.train_iteration()
        state = r.model.state_dict()
        # the clone keeps the input statistics it was fitted with
        assert all(torch.equal(v, r.model.obs_norm.state_dict()[k]) for k, v in norm.items())
        assert actor and all(torch.equal(v, state[k]) for k, v in actor.items())
        assert any(not torch.equal(v, state[k]) for k, v in critic.items())
        assert r.ppo.lr == lr
        r.train_iteration()
        assert any(not torch.equal(v, r.model.state_dict()[k]) for k, v in actor.items())
    finally:
        r.close()


def test_successes_only_keeps_the_successful_episodes_pairs():
    """Same seed, same episodes: successes_only keeps a subset of the pairs (those of episodes that
    ended in success; an episode still running when the quota is met has not) and drops the failed
    episodes' pairs."""
    from mixline.envs.registry import make_env
    from mixline.train.warm_start import collect_demonstrations
    kw = demo_env_config("coffee/grasp_lift", {"gripper": "auto"})
    got = {}
    for noise in (0.0, 1.5):
        for only in (False, True):
            env = make_env("coffee/grasp_lift", num_envs=4, seed=4, **kw)
            try:
                got[noise, only] = collect_demonstrations(env, WarmStartConfig(episodes=4, noise=noise,
                                                                               successes_only=only), seed=3)
            finally:
                env.close()
    clean, kept = got[0.0, False], got[0.0, True]
    assert clean[2]["expert_success"] == 1.0 and 0 < kept[2]["samples"] <= clean[2]["samples"]
    assert bool((kept[0][:, None] == clean[0][None]).all(-1).any(1).all())  # a subset of the same pairs
    noisy_all, noisy_ok = got[1.5, False], got[1.5, True]
    assert noisy_all[2]["expert_success"] < 1.0  # the noise makes some episodes fail
    assert 0 <= noisy_ok[2]["samples"] < noisy_all[2]["samples"]
    assert noisy_ok[2]["successes_only"] and not noisy_all[2]["successes_only"]


def test_cql_ppo_can_take_the_demonstrations_as_d_and_keeps_them_on_resume(tmp_path):
    """`ppo.cql_dataset: demonstrations`: D is the warm start's expert states, written once beside
    the checkpoints, so a resumed run (no new warm start) constrains against the same states."""
    sets = ["run.max_iterations=1", *WARM, "ppo.cql=true", "ppo.cql_dataset=demonstrations", "ppo.cql_batch=16"]
    r = _runner(tmp_path, "demo", sets)
    try:
        info = r.clone_expert()
        d = r.ppo.offline_obs
        assert d is not None and d.shape == (info["samples"], r.env.obs_dim)
        r.train()
        assert {"cql/gap", "cql/alpha_prime", "cql/bound_fraction"} <= set(r.history[-1])
        assert 0.0 <= r.history[-1]["cql/bound_fraction"] <= 1.0
        state = r.state_dict()
    finally:
        r.close()
    resumed = _runner(tmp_path, "demo", sets)
    try:
        assert resumed.ppo.offline_obs is None  # nothing until the checkpoint is loaded
        resumed.load_state_dict(state)
        assert torch.equal(resumed.ppo.offline_obs, d)
    finally:
        resumed.close()
    with pytest.raises(ConfigError, match="needs a warm start"):
        make_config("coffee/grasp_lift", "smoke", ["ppo.cql=true", "ppo.cql_dataset=demonstrations"])
