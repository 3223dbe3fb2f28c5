"""CQL on SAC and behaviour cloning: the squashed-Gaussian density, the conservative gap, the dual
update, BC recovering the data's actions, the offline runner's exact resume and the CLI."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from mixline.algos.cql import CQL, CQLConfig, TanhGaussianActor
from mixline.config import ConfigError
from mixline.data.dataset import load_flat, write_dataset
from mixline.data.recorder import Episode
from mixline.train.offline import OfflineConfig, OfflineRunner, build_offline

pytestmark = pytest.mark.timeout(300)


@pytest.fixture(autouse=True)
def _in_tmp(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny networks: more threads only add overhead
    yield
    torch.set_num_threads(threads)


def _dataset(path, episodes=8, length=25, seed=0, failed_every=0):
    """Point mass: obs (x, y, 1), expert action = clip(-x, -y) (toward the origin), reward -|pos|.
    `failed_every` k > 0: every k-th episode acts the other way (away from the origin) and is
    marked unsuccessful; the others successful."""
    rng = np.random.default_rng(seed)
    eps = []
    for k in range(episodes):
        failed = failed_every > 0 and k % failed_every == 0
        pos = rng.uniform(-1, 1, 2)
        obs, act, rew = [], [], []
        for _ in range(length):
            obs.append([*pos, 1.0])
            a = np.clip((1 if failed else -1) * pos + 0.05 * rng.standard_normal(2), -1, 1)
            act.append(a)
            pos = pos + 0.2 * a
            rew.append(-np.linalg.norm(pos))
        obs.append([*pos, 1.0])
        L = length
        eps.append(Episode(np.array(obs, np.float32), np.array(act, np.float32), np.array(rew, np.float32),
                           np.zeros(L, bool), np.r_[np.zeros(L - 1, bool), True], np.zeros(L, np.int64),
                           np.zeros(L, np.int64), failed_every > 0 and not failed, k, seed))
    return write_dataset(path, "test/point-v0", eps, "test/point", {}, 3, 2, ["scripted"])


def test_squashed_gaussian_log_prob_matches_torch_distributions():
    actor = TanhGaussianActor(3, 2, [8], "elu")
    obs = torch.randn(5, 3)
    a, logp = actor.sample(obs)
    mu, log_std = actor._dist(obs)
    dist = torch.distributions.TransformedDistribution(
        torch.distributions.Normal(mu, log_std.exp()), [torch.distributions.TanhTransform()])
    assert torch.allclose(logp, dist.log_prob(a).sum(-1), atol=1e-3)
    assert torch.allclose(actor.log_prob(obs, a), logp, atol=1e-3)
    assert (a.abs() < 1).all() and actor(obs).shape == (5, 2)


def _batch(n=64, seed=0):
    g = torch.Generator().manual_seed(seed)
    obs = torch.cat([torch.rand(n, 2, generator=g) * 2 - 1, torch.ones(n, 1)], 1)
    act = (-obs[:, :2]).clamp(-1, 1)
    return {"observations": obs, "actions": act, "rewards": -obs[:, :2].norm(dim=1),
            "next_observations": torch.cat([obs[:, :2] + 0.2 * act, torch.ones(n, 1)], 1),
            "terminals": torch.zeros(n, dtype=torch.bool)}


def test_cql_pushes_dataset_actions_above_unseen_ones():
    torch.manual_seed(0)
    b = _batch()
    algo = CQL(CQLConfig(hidden=(32, 32), num_actions=8, lagrange=False, min_q_weight=5.0, actor_lr=1e-3), 3, 2)
    algo.actor.obs_norm.update(b["observations"])
    for _ in range(300):
        stats = algo.update(b)
    with torch.no_grad():
        q_data = algo.critic(b["observations"], b["actions"]).min(0).values
        rand = torch.rand(64, 16, 2) * 2 - 1
        q_rand = algo.critic(b["observations"], rand).min(0).values.mean(1)
    assert (q_data > q_rand).float().mean() > 0.9  # conservative: unseen actions are valued lower
    assert math.isfinite(stats["loss/bellman"]) and stats["cql/gap"] > 0


def test_near_data_actions_join_the_conservative_logsumexp():
    """cql.near_data_actions: k samples around each data action join the 3n uniform and policy
    samples in the critics' call for the gap, and their importance weights use their Gaussian."""
    torch.manual_seed(0)
    b = _batch()
    for near, importance in ((0, True), (5, True), (5, False)):
        algo = CQL(CQLConfig(hidden=(16,), num_actions=3, near_data_actions=near, near_data_std=0.05,
                             importance_sample=importance), 3, 2)
        calls, q = [], algo._q
        algo._q = lambda o, a, calls=calls, q=q: calls.append(tuple(a.shape)) or q(o, a)
        stats = algo.update(b)
        assert (64, 9 + near, 2) in calls and torch.isfinite(stats["cql/gap"])
    with pytest.raises(ConfigError, match="near_data_std"):
        CQLConfig(near_data_std=0.0).validate()


def test_lagrange_alpha_prime_rises_while_the_gap_exceeds_its_target():
    torch.manual_seed(0)
    b = _batch()
    for target, direction in ((0.0, 1), (1e4, -1)):  # gap > 0 = target: raise; gap << 1e4: lower
        algo = CQL(CQLConfig(hidden=(16,), num_actions=4, target_gap=target, alpha_prime_lr=1e-2), 3, 2)
        before = algo.log_alpha_prime.item()
        for _ in range(5):
            algo.update(b)
        assert (algo.log_alpha_prime.item() - before) * direction > 0


def test_offline_preset_entries_per_algorithm(tmp_path):
    """The cpu preset's `algos: cql` entry (CQL's own settings) reaches --algo cql only; --set wins over it."""
    from mixline.train.offline import make_offline_config
    path = _dataset(tmp_path / "d")
    cql = make_offline_config(str(path), "cpu", ["cql.algo=cql"]).cql
    assert (cql.importance_sample, cql.bc_steps, cql.warm_start_spread) == (False, 12000, "head")
    awr = make_offline_config(str(path), "cpu", ["cql.algo=cql_awr"]).cql
    assert (awr.importance_sample, awr.lagrange, awr.bc_steps, awr.actor_schedule) == (False, False, 2000, "cosine")
    for other in ("cql_bc", "iql", "bc"):
        c = make_offline_config(str(path), "cpu", [f"cql.algo={other}"]).cql
        assert (c.importance_sample, c.bc_steps, c.warm_start_spread) == (True, 2000, "shared"), other
    assert make_offline_config(str(path), "cpu", ["cql.algo=cql", "cql.bc_steps=5"]).cql.bc_steps == 5


def test_bc_recovers_the_datas_actions(tmp_path):
    path = _dataset(tmp_path / "d")
    cfg = build_offline(str(path), {"run": {"updates": 600, "log_every": 200, "checkpoint_every": 600},
                                    "cql": {"algo": "bc", "hidden": [64, 64], "batch_size": 64, "actor_lr": 5e-3}})
    runner = OfflineRunner(cfg, tmp_path / "bc", writer=False)
    runner.train()
    obs = torch.tensor([[0.5, -0.5, 1.0], [-0.3, 0.2, 1.0], [0.0, 0.0, 1.0]])
    with torch.no_grad():
        a = runner.algo.actor(obs)
    assert torch.allclose(a, -obs[:, :2], atol=0.12), a
    runner.close()


def test_offline_resume_continues_bit_for_bit(tmp_path):
    path = _dataset(tmp_path / "d", episodes=2, length=10)
    sections = {"run": {"updates": 12, "log_every": 3, "checkpoint_every": 6},
                "cql": {"hidden": [16], "batch_size": 16, "num_actions": 2, "bc_steps": 4}}
    straight = OfflineRunner(build_offline(str(path), sections), tmp_path / "a", writer=False)
    straight.train()
    half = OfflineRunner(build_offline(str(path), {**sections, "run": {**sections["run"], "updates": 6}}),
                         tmp_path / "b", writer=False)
    half.train()
    from mixline.train.offline import load_offline
    resumed = OfflineRunner(build_offline(str(path), sections), tmp_path / "b", writer=False)
    resumed.load_state_dict(load_offline(tmp_path / "b"))
    resumed.train()
    for name in ("actor", "critic"):
        sa, sb = straight.algo.modules()[name].state_dict(), resumed.algo.modules()[name].state_dict()
        assert all(torch.equal(sa[k], sb[k]) for k in sa), name
    assert [h["loss/bellman"] for h in straight.history] == [h["loss/bellman"] for h in resumed.history]


def test_cosine_actor_rate_decays_to_zero_and_resumes_on_schedule(tmp_path):
    """cql.actor_lr_schedule=cosine: the actor's rate follows the update count from actor_lr to 0
    at run.updates, and a run resumed half way repeats the uninterrupted one bit for bit."""
    from mixline.train.offline import actor_lr_at, load_offline
    path = _dataset(tmp_path / "d", episodes=2, length=10)
    sections = {"run": {"updates": 12, "log_every": 3, "checkpoint_every": 6},
                "cql": {"algo": "iql", "hidden": [16], "batch_size": 16, "actor_lr": 1e-3,
                        "actor_lr_schedule": "cosine"}}
    straight = OfflineRunner(build_offline(str(path), sections), tmp_path / "a", writer=False)
    straight.train()
    assert [h["lr/actor"] for h in straight.history] == [actor_lr_at(1e-3, k, 12) for k in (2, 5, 8, 11)]
    assert actor_lr_at(1e-3, 0, 12) == 1e-3 and actor_lr_at(1e-3, 12, 12) == 0.0
    half = OfflineRunner(build_offline(str(path), sections), tmp_path / "b", writer=False)

    def interrupt(rec):  # a second Ctrl-C at update 9: the checkpoint of update 6 stands
        if rec["update"] == 9:
            raise KeyboardInterrupt

    assert half.train(progress=interrupt) == "interrupted"
    resumed = OfflineRunner(build_offline(str(path), sections), tmp_path / "b", writer=False)
    resumed.load_state_dict(load_offline(tmp_path / "b"))
    assert resumed.steps == 6
    resumed.train()
    sa, sb = straight.algo.actor.state_dict(), resumed.algo.actor.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    auto = {"algo": "iql", "actor_lr_schedule": "auto"}
    assert build_offline(str(path), {"cql": auto}).cql.actor_schedule == "cosine"
    bc = OfflineRunner(build_offline(str(path), {**sections, "cql": {**sections["cql"], **auto, "algo": "bc"}}),
                       tmp_path / "bc", writer=False)
    bc.train()  # "auto" leaves every algorithm but IQL and CQL-AWR at its constant rate
    assert [h["lr/actor"] for h in bc.history] == [1e-3] * 4
    # a run saved before the key existed (it learned at a constant rate) resumes at one
    old = straight.cfg.to_dict()
    del old["cql"]["actor_lr_schedule"]
    assert OfflineConfig.from_dict(old).cql.actor_schedule == "constant"
    with pytest.raises(ConfigError, match="actor_lr_schedule"):
        build_offline(str(path), {"cql": {"actor_lr_schedule": "linear"}})
    # cql.bc_lr: the warm start's own rate, then the actor's
    warm = OfflineRunner(build_offline(str(path), {**sections, "cql": {
        "algo": "cql", "hidden": [16], "batch_size": 16, "num_actions": 2, "actor_lr": 3e-5, "bc_steps": 4,
        "bc_lr": 1e-3}}), tmp_path / "warm", writer=False)
    warm.train()
    assert [h["lr/actor"] for h in warm.history] == [1e-3, 3e-5, 3e-5, 3e-5]  # updates 3 (warm), 6, 9, 12
    with pytest.raises(ConfigError, match="bc_lr"):
        build_offline(str(path), {"cql": {"bc_lr": -1.0}})


def test_offline_cli_trains_exports_and_refuses_bad_input(tmp_path, capsys):
    from mixline.cli import main
    path = _dataset(tmp_path / "d", episodes=2, length=10)
    run = tmp_path / "run"
    assert main(["offline", "--dataset", str(path), "--preset", "smoke", "--run-dir", str(run), "--quiet"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["updates"] == 20 and (run / "policy.pt").is_file() and (run / "history.jsonl").is_file()
    scripted = torch.jit.load(str(run / "policy.pt"))
    assert scripted(torch.zeros(4, 3)).shape == (4, 2)
    assert main(["offline", "--run-dir", str(run), "--resume", "--set", "run.updates=25", "--quiet"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["updates"] == 25
    assert main(["offline", "--dataset", str(tmp_path / "none"), "--preset", "smoke", "--quiet"]) == 2
    assert "no dataset" in capsys.readouterr().err
    assert main(["offline", "--dataset", str(path), "--preset", "smoke", "--set", "cql.batchsize=3"]) == 2
    assert "batch_size" in capsys.readouterr().err
    # the learner's device: cpu named explicitly learns the same networks; an unknown one is refused
    for name, extra in (("default", []), ("cpu", ["--set", "run.device=cpu"])):
        assert main(["offline", "--dataset", str(path), "--preset", "smoke", "--run-dir", str(tmp_path / name),
                     "--quiet", *extra]) == 0
    capsys.readouterr()
    pair = [torch.jit.load(str(tmp_path / name / "policy.pt")).parameters() for name in ("default", "cpu")]
    assert all(torch.equal(a, b) for a, b in zip(*pair))
    for bad, needle in (("tpu", "must be cpu, cuda or cuda:N"), ("cuda:x", "must be cpu, cuda or cuda:N")):
        assert main(["offline", "--dataset", str(path), "--preset", "smoke", "--set", f"run.device={bad}"]) == 2
        err = capsys.readouterr().err
        assert needle in err and len(err.strip().splitlines()) == 1


def test_torchrun_two_cpu_ranks_train_offline_on_shards_in_sync(tmp_path):
    """2 ranks with gloo: each samples its own shard, gradients are averaged, networks stay equal."""
    import subprocess
    import sys
    path = _dataset(tmp_path / "d", episodes=2, length=10)
    run = tmp_path / "ddp"
    proc = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
                           "-m", "mixline", "offline", "--dataset", str(path), "--preset", "smoke", "--run-dir",
                           str(run), "--quiet", "--set", "run.updates=6", "--set", "run.log_every=3"],
                          capture_output=True, text=True, timeout=240)
    # the ranks' own errors come first, torchrun's summary last: show both (an intermittent SIGABRT
    # of one rank under heavy load, seen twice on 2026-12-18, had only the summary)
    assert proc.returncode == 0, proc.stderr[:4000] + "\n...\n" + proc.stderr[-1500:]
    summaries = [json.loads(x) for x in proc.stdout.splitlines() if x.startswith("{")]
    assert len(summaries) == 1 and summaries[0]["world_size"] == 2 and summaries[0]["ranks_in_sync"] is True
    hist = [json.loads(x) for x in (run / "history.jsonl").read_text().splitlines()]
    assert [h["update"] for h in hist] == [3, 6]  # one writer


def test_offline_shards_split_the_dataset_between_ranks(tmp_path, monkeypatch):
    from mixline import distributed
    path = _dataset(tmp_path / "d", episodes=2, length=10)
    sections = {"cql": {"hidden": [16], "batch_size": 64, "num_actions": 2}}
    shards = []
    for rank in (0, 1):
        monkeypatch.setattr(distributed, "rank", lambda r=rank: r)
        monkeypatch.setattr(distributed, "world_size", lambda: 2)
        r = OfflineRunner(build_offline(str(path), sections), tmp_path / f"r{rank}", writer=False)
        obs = r.batch()["observations"]
        shards.append({tuple(o.tolist()) for o in r.data["observations"][r.shard]})
        assert {tuple(o.tolist()) for o in obs} <= shards[-1]
    assert not shards[0] & shards[1] and len(shards[0]) + len(shards[1]) == 20


def test_eval_runs_an_offline_policy_on_its_datasets_task(tmp_path, capsys):
    from mixline.cli import main
    ds = tmp_path / "ds"
    assert main(["collect", "--source", "expert", "--episodes", "2", "--num-envs", "2", "--out", str(ds),
                 "--set", "env.episode_length=12", "--threads", "1", "--quiet"]) == 0
    run = tmp_path / "cql"
    assert main(["offline", "--dataset", str(ds), "--preset", "smoke", "--run-dir", str(run), "--quiet"]) == 0
    capsys.readouterr()
    assert main(["eval", str(run), "--episodes", "2", "--num-envs", "2", "--json", "--quiet", "--threads", "1"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["task"] == "coffee/full" and r["policy_kind"] == "offline" and r["episodes"] == 2
    assert r["episode_length"] == 12 and r["trained_iterations"] == 20 and r["wait_phase"] is None


def test_conservative_gap_matches_a_hand_computed_value():
    from mixline.algos.cql import conservative_gap
    # one critic, two states, three sampled actions each (temperature 1, then 2)
    q = torch.tensor([[[1.0, 2.0, 0.5], [0.0, -1.0, 3.0]]])
    logd = torch.tensor([[math.log(0.5), -1.0, 0.0], [0.0, 0.0, -2.0]])
    q_data = torch.tensor([[1.5, 2.0]])
    s1 = math.log(math.exp(1.0 - math.log(0.5)) + math.exp(3.0) + math.exp(0.5)) - 1.5
    s2 = math.log(math.exp(0.0) + math.exp(-1.0) + math.exp(5.0)) - 2.0
    assert conservative_gap(q, logd, q_data, 1.0).item() == pytest.approx((s1 + s2) / 2, abs=1e-5)
    t2 = 2 * math.log(math.exp((1.0 - math.log(0.5)) / 2) + math.exp(1.5) + math.exp(0.25)) - 1.5
    t2b = 2 * math.log(math.exp(0.0) + math.exp(-0.5) + math.exp(2.5)) - 2.0
    assert conservative_gap(q, logd, q_data, 2.0).item() == pytest.approx((t2 + t2b) / 2, abs=1e-5)


def test_critic_ensemble_equals_its_members_run_one_by_one():
    from mixline.algos.cql import QEnsemble
    from mixline.algos.normalizer import RunningNorm
    torch.manual_seed(0)
    q = QEnsemble(3, 2, [8, 4], "elu", RunningNorm(3), n=3)
    obs, act = torch.randn(5, 3), torch.rand(5, 7, 2) * 2 - 1  # 7 sampled actions per state
    out = q(obs, act)
    assert out.shape == (3, 5, 7)
    x = torch.cat([q.obs_norm(obs).unsqueeze(1).expand(-1, 7, -1), act], -1)
    layers = [m for m in q.net if hasattr(m, "weight")]
    for k in range(3):
        w_first = torch.cat([q.w_obs[k], q.w_act[k]], 0)  # the split first layer is one linear map
        h = torch.nn.functional.elu(x @ w_first + q.b_first[k])
        for i, lin in enumerate(layers):
            h = h @ lin.weight[k] + lin.bias[k]
            h = torch.nn.functional.elu(h) if i < len(layers) - 1 else h
        assert torch.allclose(out[k], h.squeeze(-1), atol=1e-5)
    assert torch.allclose(q(obs, act[:, 0]), out[:, :, 0], atol=1e-6)  # one action per state
    assert not torch.allclose(out[0], out[1])  # members are initialized independently


def test_warm_start_fits_mean_and_spread_and_holds_alpha():
    torch.manual_seed(0)
    b = _batch()
    algo = CQL(CQLConfig(hidden=(32, 32), num_actions=2, bc_steps=200, actor_lr=3e-3), 3, 2)
    algo.actor.obs_norm.update(b["observations"])
    alpha0 = algo.log_alpha.item()
    for _ in range(200):
        algo.update(b)
    assert algo.log_alpha.item() == alpha0  # no entropy term in the warm start, so α is not tuned yet
    with torch.no_grad():
        err = (algo.actor(b["observations"]) - b["actions"]).abs().mean().item()
        _, log_std = algo.actor._dist(b["observations"])
    assert err < 0.1 and log_std.exp().mean().item() < 0.5  # the data are deterministic: a tight fit
    algo.update(b)
    assert algo.log_alpha.item() != alpha0


def test_fresh_actor_optimizer_restarts_adam_when_the_warm_start_ends():
    torch.manual_seed(0)
    b = _batch()
    for fresh in (False, True):
        algo = CQL(CQLConfig(hidden=(16,), num_actions=2, bc_steps=3, fresh_actor_optimizer=fresh), 3, 2)
        for _ in range(4):
            algo.update(b)
        steps = {int(st["step"]) for st in algo.actor_opt.state.values()}
        assert steps == ({1} if fresh else {4})  # the first CQL step is Adam's first, or its fourth


def test_alpha_lr_zero_holds_the_temperature():
    torch.manual_seed(0)
    b = _batch()
    algo = CQL(CQLConfig(hidden=(32, 32), num_actions=2, alpha_lr=0.0, init_alpha=0.01), 3, 2)
    algo.actor.obs_norm.update(b["observations"])
    for _ in range(5):
        stats = algo.update(b)
    assert algo.log_alpha.item() == pytest.approx(math.log(0.01), abs=1e-7)  # float32 of log 0.01, untouched
    assert stats["sac/alpha"].item() == pytest.approx(0.01, rel=1e-6)
    assert torch.isfinite(stats["loss/actor"])


def test_warm_start_spread_on_the_head_leaves_the_trunk_to_the_mean():
    """cql.warm_start_spread: head: the same (mean, log-std), but the spread's likelihood reaches only
    the log-std's output columns; shared, it trains the trunk the mean's fit needs too."""
    from mixline.config import ConfigError
    torch.manual_seed(0)
    b = _batch()
    actor = TanhGaussianActor(3, 2, [16, 16], "elu")
    for head_only in (False, True):
        mu, log_std = actor._dist(b["observations"], std_head_only=head_only)
        ref_mu, ref_log_std = actor._dist(b["observations"])
        assert torch.allclose(mu, ref_mu, atol=1e-6) and torch.allclose(log_std, ref_log_std, atol=1e-6)
        actor.zero_grad()
        u = torch.atanh(b["actions"].clamp(-0.999, 0.999))
        (-(-(u - mu.detach()) ** 2 / (2 * log_std.exp() ** 2) - log_std).sum()).backward()  # a spread NLL
        trunk = [torch.zeros(1) if p.grad is None else p.grad for p in actor.net[:-1].parameters()]
        last_w, last_b = actor.net[-1].weight.grad, actor.net[-1].bias.grad
        assert last_w[2:].abs().sum() > 0 and last_w[:2].abs().sum() == 0 and last_b[:2].abs().sum() == 0
        assert all(g.abs().sum() > 0 for g in trunk) != head_only  # head only: no trunk gradient at all
        assert any(g.abs().sum() > 0 for g in trunk) != head_only
    with pytest.raises(ConfigError, match="cql.warm_start_spread"):
        CQLConfig(warm_start_spread="trunk").validate()


@pytest.mark.parametrize("backup", ["sample", "mean"])
def test_both_backups_train_and_a_bad_one_is_refused(backup):
    from mixline.config import ConfigError
    torch.manual_seed(0)
    algo = CQL(CQLConfig(hidden=(16,), num_actions=2, backup=backup), 3, 2)
    stats = algo.update(_batch())
    assert math.isfinite(stats["loss/bellman"])
    with pytest.raises(ConfigError, match="backup"):
        build_offline("d", {"cql": {"backup": "max"}})


def test_bc_weight_holds_the_actor_on_the_datas_actions():
    """The reward ignores the action, so only the BC term ties the policy to the data: with it
    (CQL+BC) the actor reproduces the data's actions; CQL (same start, same batches, the same
    bc_weight set) has no BC term and does not."""
    b = _batch()
    errs = {}
    for w, algo_name in ((0.0, "cql"), (10.0, "cql_bc")):
        torch.manual_seed(0)
        algo = CQL(CQLConfig(algo=algo_name, hidden=(32, 32), num_actions=2, actor_lr=3e-3, bc_weight=10.0), 3, 2)
        algo.actor.obs_norm.update(b["observations"])
        for _ in range(300):
            algo.update(b)
        with torch.no_grad():
            errs[w] = (algo.actor(b["observations"]) - b["actions"]).abs().mean().item()
    assert errs[10.0] < 0.1 and errs[10.0] < 0.5 * errs[0.0], errs
    with pytest.raises(ConfigError, match="bc_weight"):
        build_offline("d", {"cql": {"bc_weight": -1}})



def test_actor_hidden_sizes_the_actor_only_and_survives_export(tmp_path):
    from mixline.train.offline import load_offline_policy
    path = _dataset(tmp_path / "d", episodes=2, length=10)
    cfg = build_offline(str(path), {"run": {"updates": 4, "log_every": 2, "checkpoint_every": 4},
                                    "cql": {"hidden": [16], "actor_hidden": [32, 24], "batch_size": 8,
                                            "num_actions": 2}})
    runner = OfflineRunner(cfg, tmp_path / "r", writer=False)
    runner.train()
    widths = lambda m: [p.shape[0] for n, p in m.named_parameters() if n.endswith("weight") and p.dim() == 2]
    assert widths(runner.algo.actor)[:2] == [32, 24]
    assert runner.algo.critic.w_obs.shape[-1] == 16
    actor, loaded_cfg, _ = load_offline_policy(tmp_path / "r")
    assert loaded_cfg.cql.actor_hidden == (32, 24) and widths(actor) == widths(runner.algo.actor)
    runner.close()
    with pytest.raises(ConfigError, match="actor_hidden"):
        build_offline("d", {"cql": {"actor_hidden": ["a"]}})


def test_shipped_whole_task_policy_solves_the_full_task(capsys):
    # Regression for checkpoints/whole_task: it builds its own 77-entry env (observe_stage) from the
    # env config it carries and solves most short evaluations.
    from pathlib import Path

    from mixline.cli import main
    ckpt = Path(__file__).resolve().parents[1] / "checkpoints" / "whole_task" / "policy_checkpoint.pt"
    assert main(["eval", str(ckpt), "--episodes", "8", "--num-envs", "8", "--seed", "7", "--threads", "1",
                 "--json", "--quiet"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["policy_kind"] == "offline" and r["env_config"]["observe_stage"] is True
    assert r["successes"] >= 6, f"shipped whole-task policy solved only {r['successes']}/8"


def test_expectile_loss_weighs_targets_above_and_below():
    from mixline.algos.iql import expectile_loss
    diff = torch.tensor([2.0, -2.0])  # target above the estimate, target below
    assert float(expectile_loss(diff, 0.7)) == pytest.approx((0.7 * 4 + 0.3 * 4) / 2)
    assert float(expectile_loss(torch.tensor([1.0]), 0.9)) == pytest.approx(0.9)
    assert float(expectile_loss(torch.tensor([-1.0]), 0.9)) == pytest.approx(0.1)
    # the minimiser of E[loss(x - v)] over v is the τ-expectile: above the mean for τ > 0.5
    x = torch.tensor([0.0, 0.0, 0.0, 1.0])
    v = torch.zeros((), requires_grad=True)
    opt = torch.optim.SGD([v], lr=0.5)
    for _ in range(500):
        opt.zero_grad()
        expectile_loss(x - v, 0.9).backward()
        opt.step()
    assert float(v.detach()) == pytest.approx(0.75, abs=1e-3)  # 0.9·(1 − v) = 3·0.1·v


def _bandit(n: int = 2048, seed: int = 0):
    """One-step episodes, one state: dataset actions uniform in [-1, 1]², reward −|a − (0.5, 0.5)|²:
    copying the data's average action (≈ 0) is far from the best action (0.5, 0.5)."""
    g = torch.Generator().manual_seed(seed)
    act = torch.rand((n, 2), generator=g) * 2 - 1
    obs = torch.ones((n, 3))
    return {"observations": obs, "actions": act, "rewards": -((act - 0.5) ** 2).sum(-1),
            "next_observations": obs, "terminals": torch.ones(n, dtype=torch.bool)}


def _fit_bandit(algo: str, **kw):
    """(the learned action at the bandit's state, the last update's statistics) after 1,500 updates."""
    from mixline.algos.cql import CQLConfig, make_offline_algo
    data = _bandit()
    torch.manual_seed(0)
    cfg = CQLConfig(algo=algo, hidden=(32, 32), batch_size=256, actor_lr=3e-3, critic_lr=3e-3, reward_scale=1.0,
                    beta=3.0, expectile=0.9, **kw)
    learner = make_offline_algo(cfg, 3, 2)
    learner.actor.obs_norm.update(data["observations"])
    g = torch.Generator().manual_seed(1)
    for _ in range(1500):
        idx = torch.randint(len(data["actions"]), (cfg.batch_size,), generator=g)
        stats = learner.update({k: v[idx] for k, v in data.items()})
    return learner.actor(data["observations"][:1])[0].detach(), stats


def test_iql_prefers_the_better_actions_of_imperfect_data_where_bc_copies_their_average():
    best = torch.tensor([0.5, 0.5])
    bc, _ = _fit_bandit("bc")
    iql, stats = _fit_bandit("iql", awr_loss="log_prob")
    assert float((bc - best).norm()) > 0.5  # BC: the data's average action, near 0
    assert float((iql - best).norm()) < 0.25  # IQL: close to the best action in the data
    assert {"loss/value", "iql/v_mean", "iql/weight_mean", "iql/weight_max", "q/data_mean"} <= set(stats) and all(
        torch.isfinite(v) for v in stats.values())


def test_iql_mse_extraction_also_prefers_the_better_actions():
    """awr_loss mse (advantage-weighted squared error, the default): the same preference for the
    better data."""
    iql, _ = _fit_bandit("iql", awr_loss="mse")
    assert float((iql - torch.tensor([0.5, 0.5])).norm()) < 0.25


def test_cql_awr_prefers_the_better_actions_with_its_conservative_term_on():
    """CQL-AWR (CQL's critics, the actor by advantage-weighted regression on the data's actions)
    moves toward the best action in the data where BC copies their average (≈ 0, 0.71 from the
    best); its conservative term keeps its full weight (α′ fixed at 1) and its actor loss is
    weighted regression, not BC. (The term pushes Q down where the policy's own samples lie, so
    on this wide data it holds the policy short of the best action: ~0.39 from it; without the
    term ~0.08.)"""
    awr, stats = _fit_bandit("cql_awr", lagrange=False, importance_sample=False, max_weight=100.0, bc_steps=200)
    assert float((awr - torch.tensor([0.5, 0.5])).norm()) < 0.5 and float(awr.min()) > 0.1, awr
    assert float(stats["cql/alpha_prime"]) == 1.0 and float(stats["loss/cql"]) != 0.0
    # the weights differ between the data's actions (equal weights would make the loss BC's)
    assert float(stats["awr/weight_max"]) > 1.5 * float(stats["awr/weight_mean"])
    assert float(stats["sac/alpha"]) == 1.0  # no entropy term: α is not tuned


def test_filtered_bc_copies_the_successful_episodes_only(tmp_path, capsys):
    """Half the episodes push away from the origin and fail: BC averages them toward 0, filtered BC
    (`--algo filtered_bc`: BC on the successful episodes) keeps the successful behaviour."""
    from mixline.cli import main
    from mixline.train.offline import load_offline, successful_episodes
    path = _dataset(tmp_path / "d", episodes=16, failed_every=2)
    flat = load_flat(path)
    kept = successful_episodes(flat, path)
    assert len(kept["actions"]) == len(flat["actions"]) // 2 and kept["success"].all()
    sets = ["--set", "run.updates=600", "--set", "run.log_every=200", "--set", "cql.hidden=[64,64]",
            "--set", "cql.batch_size=64", "--set", "cql.actor_lr=5e-3", "--set", "cql.bc_steps=0"]
    obs = torch.tensor([[0.5, -0.5, 1.0], [-0.3, 0.2, 1.0]])
    actions = {}
    for algo in ("bc", "filtered_bc"):
        assert main(["offline", "--dataset", str(path), "--algo", algo, "--run-dir", algo, "--quiet", *sets]) == 0
        assert json.loads(capsys.readouterr().out)["algo"] == algo
        with torch.no_grad():
            actions[algo] = torch.jit.load(f"{algo}/policy.pt")(obs)
    assert load_offline("filtered_bc")["config"]["run"]["episodes"] == "successful"
    assert torch.allclose(actions["filtered_bc"], -obs[:, :2], atol=0.15), actions
    assert actions["bc"].abs().max() < 0.25  # the two behaviours averaged
    none = _dataset(tmp_path / "n", episodes=2)  # no successful episode
    with pytest.raises(ConfigError, match="no successful episode"):
        successful_episodes(load_flat(none), none)


def test_critic_diagnostics_are_logged_and_change_nothing_learned(tmp_path):
    """Every run.diag_every updates: Q of data, policy and random actions, the policy's distance
    from the data, the success AUC; a run without them learns the same networks bit for bit."""
    from mixline.train.offline import roc_auc
    path = _dataset(tmp_path / "d", episodes=8, failed_every=2)
    params = {}
    for every in (20, 0):
        cfg = build_offline(str(path), {"run": {"updates": 40, "log_every": 20, "checkpoint_every": 40,
                                                "diag_every": every, "diag_samples": 64},
                                        "cql": {"algo": "cql", "hidden": [32, 32], "batch_size": 32, "num_actions": 2}})
        runner = OfflineRunner(cfg, tmp_path / f"r{every}", writer=False)
        runner.train()
        params[every] = [p.detach().clone() for p in runner.algo.parameters()]
        if every:
            rec = runner.history[-1]
            assert {"diag/action_rms", "diag/q_data", "diag/q_policy", "diag/q_random",
                    "diag/policy_above_data", "diag/success_auc"} <= set(rec)
            assert 0.0 <= rec["diag/success_auc"] <= 1.0 and rec["diag/action_rms"] > 0
        else:
            assert not any(k.startswith("diag/") for r in runner.history for k in r)
        runner.close()
    assert all(torch.equal(a, b) for a, b in zip(params[20], params[0]))
    assert roc_auc(torch.tensor([3.0, 2.0, 1.0, 1.0]), torch.tensor([1, 1, 0, 1])) == pytest.approx((1 + 1 + 0.5) / 3)


def test_absorbing_success_makes_the_success_step_terminal_with_its_value():
    """cql.success absorbing: the last transition of each successful episode (a time-out) becomes
    terminal and gains γ/(1 − γ) × the full task's per-step pay after success (its last stage
    offset); failed episodes and the other transitions are unchanged."""
    from mixline.tasks.coffee import reward_table
    from mixline.tasks.coffee.config import CoffeeConfig
    from mixline.train.offline import absorbing_success
    flat = {"terminals": np.array([False, False, False, False, True]),
            "timeouts": np.array([False, True, False, True, False]),
            "success": np.array([True, True, False, False, False]),
            "rewards": np.ones(5, np.float32)}
    meta = {"task": "coffee/full", "env_config": {"truncate_on_success": True}}
    out = absorbing_success(flat, meta, 0.99)
    tail = 0.99 / 0.01 * reward_table.stage_offsets(CoffeeConfig(stage="full", truncate_on_success=True))[-1]
    assert tail > 1000 and out["terminals"].tolist() == [False, True, False, False, True]
    assert out["rewards"][1] == pytest.approx(1 + tail, rel=1e-5)
    assert out["rewards"][[0, 2, 3, 4]].tolist() == [1, 1, 1, 1]


def test_stage_rewards_pay_each_completed_stage_once_and_end_successful_episodes():
    """cql.reward stages: a transition pays the stages it completes (stage is the stage reached
    after the step), a success step at least 1, the success step is terminal; a failed episode
    pays only the stages it completed, whatever the task's dense reward paid."""
    from mixline.train.offline import stage_rewards
    # episode 0: full task, reaches stages 1, 2 and done (success); episode 1: stops in stage 1;
    # episode 2: a stage task (stage stays 0) that succeeds
    flat = {"episode": np.array([0, 0, 0, 0, 0, 1, 1, 1, 2, 2]),
            "stage": np.array([0, 1, 1, 2, 3, 0, 1, 1, 0, 0]),
            "success": np.array([True] * 5 + [False] * 3 + [True] * 2),
            "terminals": np.zeros(10, bool), "rewards": np.full(10, 50.0, np.float32)}
    out = stage_rewards(flat)
    assert out["rewards"].tolist() == [0, 1, 0, 1, 1, 0, 1, 0, 0, 1]
    assert np.flatnonzero(out["terminals"]).tolist() == [4, 9]
    assert out["rewards"].dtype == np.float32 and flat["rewards"][0] == 50.0  # the input is not changed


def test_stage_rewards_exclude_the_absorbing_success_value():
    from mixline.train.offline import make_offline_config
    with pytest.raises(ConfigError, match="cql.reward.*cql.success"):
        make_offline_config("ds", "smoke", ["cql.reward=stages", "cql.success=absorbing"])
    with pytest.raises(ConfigError, match="'sparse' is not one of"):
        make_offline_config("ds", "smoke", ["cql.reward=sparse"])


def test_offline_cli_trains_iql_and_its_policy_evaluates_like_cqls(tmp_path, capsys):
    from mixline.cli import main
    from mixline.train.offline import load_offline_policy
    ds = _dataset(tmp_path / "ds")
    run = tmp_path / "iql"
    assert main(["offline", "--dataset", str(ds), "--algo", "iql", "--preset", "smoke", "--run-dir", str(run),
                 "--quiet", "--set", "run.updates=40"]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["algo"] == "iql" and res["updates"] == 40 and (run / "policy.pt").is_file()
    actor, cfg, ckpt = load_offline_policy(run)
    assert cfg.cql.algo == "iql" and "value" in ckpt["algo"]
    assert actor(torch.zeros(4, 3)).shape == (4, 2)
    assert main(["offline", "--run-dir", str(run), "--resume", "--quiet", "--set", "run.updates=60"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["updates"] == 60
    # the slim policy checkpoint: the same actor at a fraction of the size, loaded like the run
    slim = run / "policy_checkpoint.pt"
    assert slim.stat().st_size < 0.5 * (run / "checkpoints" / "latest.pt").stat().st_size
    slim_actor, _, slim_ckpt = load_offline_policy(slim)
    full_actor = load_offline_policy(run / "checkpoints" / "latest.pt")[0]
    x = torch.randn(5, 3)
    assert torch.equal(slim_actor(x), full_actor(x)) and "value" not in slim_ckpt["algo"]


def _narrow_policy_batch(n=128, action_dim=12, seed=0):
    """States with one data action each (a fixed function of the state), a reward that ignores the
    action; and a frozen narrow policy 0.3 off the data's action in every dim."""
    g = torch.Generator().manual_seed(seed)
    obs = torch.rand(n, 3, generator=g) * 2 - 1
    w = torch.randn(3, action_dim, generator=g)
    act = torch.tanh(obs @ w) * 0.6
    b = {"observations": obs, "actions": act, "rewards": torch.zeros(n), "next_observations": obs,
         "terminals": torch.ones(n, dtype=torch.bool)}

    def frozen(o, _w=w):
        return torch.atanh(torch.tanh(o @ _w) * 0.6 + 0.3), torch.full((len(o), action_dim), math.log(0.02))
    return b, frozen


def test_without_importance_sampling_cql_pushes_down_a_narrow_policys_own_actions():
    """Issue 26's diagnosis: a narrow policy's log-density is tens of nats above the uniform
    proposal's, so in CQL(H)'s importance-sampled logsumexp its samples weigh nothing and its own
    actions are pushed down only as far as the random actions' push generalizes; over the raw Q
    values (importance_sample false) the term pushes them down directly, several times as far."""
    push = {}
    for importance_sample in (True, False):
        torch.manual_seed(0)
        b, frozen = _narrow_policy_batch()
        algo = CQL(CQLConfig(hidden=(64, 64), num_actions=8, lagrange=False, min_q_weight=1.0,
                             importance_sample=importance_sample), 3, 12)
        algo.actor.obs_norm.update(b["observations"])
        algo.actor._dist = algo._dist = frozen  # the policy stays where it is: only the critics learn
        algo.actor_opt.step = lambda *a, **k: None
        for _ in range(400):
            algo.update(b)
        with torch.no_grad():
            q_data, q_pi = (algo.critic(b["observations"], a).min(0).values
                            for a in (b["actions"], algo.actor(b["observations"])))
            push[importance_sample] = (q_data - q_pi).mean().item()
            _, logp = algo.actor.sample(b["observations"])
        assert logp.mean().item() - 12 * math.log(0.5) > 30  # the policy's density over the proposal's
    assert push[False] > 3 * push[True] > 0


@pytest.mark.parametrize("algo", ["cql", "iql"])
def test_fused_and_compiled_offline_update_learns_what_the_reference_update_learns(algo):
    """Adam's fused kernel and the torch.compile'd networks change speed, not learning: after 30
    updates (the CQL ones past a 10-update warm start) the parameters match the reference path
    (per-parameter Adam loop, eager networks) within float32 rounding, and the diagnostics too."""
    from mixline.algos.cql import make_offline_algo

    def run(**kw):
        torch.manual_seed(0)
        cfg = CQLConfig(**{"algo": algo, "hidden": (64, 32), "batch_size": 64, "num_actions": 3, "bc_steps": 10,
                           "actor_lr": 1e-3, **kw})
        learner = make_offline_algo(cfg, 3, 2)
        batches = [_batch(64, seed=s) for s in range(30)]
        learner.actor.obs_norm.update(torch.cat([b["observations"] for b in batches]))
        for b in batches:
            stats = learner.update(b)
        return [p.detach().clone() for p in learner.parameters()], {k: float(v) for k, v in stats.items()}

    ref, ref_stats = run()
    fast, fast_stats = run(fused_optimizer=True, compile=True)
    assert max(float((a - b).abs().max()) for a, b in zip(ref, fast)) < 1e-4
    moved = max(float((a - b).abs().max()) for a, b in zip(ref, run(actor_lr=2e-3)[0]))
    assert moved > 1e-3  # a different learning rate moves the parameters far more than the tolerance
    for k, v in ref_stats.items():
        assert fast_stats[k] == pytest.approx(v, rel=1e-3, abs=1e-5), k


def test_action_gradient_penalty_flattens_q_at_the_data_actions():
    """cql.action_gradient_penalty: λ|∇ₐ min Q|² at the data's actions joins the critics' loss (logged
    as cql/action_slope) and leaves Q flatter there than the same learner without it."""
    from mixline.algos.cql import action_slope
    b = _batch()
    slopes = {}
    for lam in (0.0, 10.0):
        torch.manual_seed(0)
        algo = CQL(CQLConfig(hidden=(32, 32), num_actions=4, lagrange=False, action_gradient_penalty=lam), 3, 2)
        algo.actor.obs_norm.update(b["observations"])
        for _ in range(150):
            stats = algo.update(b)
        assert ("cql/action_slope" in stats) == (lam > 0)
        slopes[lam] = float(action_slope(algo.critic, b["observations"], b["actions"]))
    assert slopes[10.0] < 0.2 * slopes[0.0], slopes
    with pytest.raises(ConfigError, match="action_gradient_penalty"):
        CQLConfig(action_gradient_penalty=-1.0).validate()


def test_one_backward_through_disjoint_losses_steps_each_network_as_its_own_step_would():
    """joint_step (IQL's critics and actor): the sum of two disjoint networks' losses, one backward,
    each optimizer stepped and each network clipped on its own, gives bit-identical parameters."""
    from mixline.algos.cql import gradient_step, joint_step

    def nets():
        torch.manual_seed(0)
        a, b = torch.nn.Linear(3, 4), torch.nn.Linear(3, 2)
        return a, b, torch.optim.Adam(a.parameters(), lr=1e-2), torch.optim.Adam(b.parameters(), lr=3e-3)

    x = torch.randn(16, 3)
    a, b, oa, ob = nets()
    for _ in range(5):
        gradient_step(oa, (a(x) ** 2).sum(), a.parameters(), max_grad_norm=0.5)
        gradient_step(ob, (b(x) - 1).abs().mean(), b.parameters(), max_grad_norm=0.5)
    ja, jb, joa, job = nets()
    for _ in range(5):
        joint_step((ja(x) ** 2).sum() + (jb(x) - 1).abs().mean(), [(joa, ja.parameters()), (job, jb.parameters())],
                   max_grad_norm=0.5)
    for p, q in zip([*a.parameters(), *b.parameters()], [*ja.parameters(), *jb.parameters()]):
        assert torch.equal(p, q)
    assert not torch.equal(nets()[0].weight, ja.weight)  # they moved
