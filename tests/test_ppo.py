"""PPO pieces (GAE, time-out bootstrap, adaptive KL, normalizer), wait masks on the real env,
exact checkpoint/resume, and a training run that must improve on a tiny problem."""
from __future__ import annotations

import dataclasses
import json
import math

import pytest
import torch

from mixline.algos.networks import gaussian_log_prob
from mixline.algos.normalizer import RunningNorm
from mixline.algos.ppo import PPO, PPOConfig, adapt_lr
from mixline.algos.storage import RolloutStorage, gae
from mixline.algos.wait import WaitConfig, WaitPhase, WaitSchedule
from mixline.config import ConfigError
from mixline.train.config import build, make_config, parse_sets
from mixline.train.runner import OnPolicyRunner

pytestmark = pytest.mark.timeout(300)


@pytest.fixture(autouse=True)
def _in_tmp(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # MuJoCo appends its warnings to ./MUJOCO_LOG.TXT


class ToyReach:
    """2-D point reaching a target: obs (pos, target), action = velocity, reward -|pos - target|,
    20-step episodes (time-outs), leaving the ±2 box is a failure. Batched, no physics. Each axis
    is an action group; info["group_reward"] splits the reward by axis (-|dx|, -|dy|, scaled to
    sum to the reward)."""

    obs_dim, action_dim = 4, 2

    class task:
        action_groups = {"x": [0], "y": [1]}

        @staticmethod
        def passive_actions():
            return None

    def __init__(self, num_envs: int, seed: int = 0, episode_length: int = 20):
        self.num_envs, self.device, self.episode_length = num_envs, torch.device("cpu"), episode_length
        self.generator = torch.Generator().manual_seed(seed)
        self.t = torch.zeros(num_envs, dtype=torch.long)
        self.ret = torch.zeros(num_envs)
        self.infos, self.truncates = [], []

    def _sample(self, n):
        return torch.rand((n, 4), generator=self.generator) * 2 - 1

    def reset(self):
        self.s = self._sample(self.num_envs)
        self.t.zero_()
        self.ret.zero_()
        return self.s.clone()

    def step(self, a, truncate=None):
        self.truncates.append(truncate)
        a = a.clamp(-1, 1)
        self.s[:, :2] += 0.2 * a
        d = torch.linalg.vector_norm(self.s[:, :2] - self.s[:, 2:], dim=1)
        reward = -d
        self.t += 1
        self.ret += reward
        terminated = (self.s[:, :2].abs() > 2).any(1)
        truncated = ((self.t >= self.episode_length) | (False if truncate is None else truncate)) & ~terminated
        done = terminated | truncated
        err = (self.s[:, :2] - self.s[:, 2:]).abs()
        split = -err * (d / err.sum(1).clamp_min(1e-9))[:, None]
        info = {"reward_terms": {"distance": reward}, "done": done, "group_reward": split,
                "grasped": err < 0.3}  # per axis: on target (a stand-in for a per-arm grasp)
        obs = self.s.clone()
        if bool(done.any()):
            ids = torch.nonzero(done).squeeze(1)
            info["final_obs"] = obs.clone()
            info["episode"] = {"return": self.ret[ids].clone(), "length": self.t[ids].clone(), "env_ids": ids,
                               "success": torch.zeros(len(ids), dtype=torch.bool)}
            self.s[ids] = self._sample(len(ids))
            self.t[ids] = 0
            self.ret[ids] = 0
            obs[ids] = self.s[ids]
        self.infos.append(info)
        return obs, reward, terminated, truncated, info

    def state_dict(self):
        return {"s": self.s.clone(), "t": self.t.clone(), "ret": self.ret.clone(), "g": self.generator.get_state()}

    def load_state_dict(self, d):
        self.s, self.t, self.ret = d["s"].clone(), d["t"].clone(), d["ret"].clone()
        self.generator.set_state(d["g"])

    def close(self):
        pass


def _toy_cfg(**run):
    return build("toy/reach", {"run": {"num_envs": 32, "max_iterations": 40, "seed": 0, **run},
                               "ppo": {"hidden": [32, 32], "horizon": 16, "epochs": 4, "minibatches": 2,
                                       "lr": 3e-3, "reward_scale": 0.1}})


# -- GAE and the time-out bootstrap --------------------------------------------------------------
def test_gae_matches_a_hand_computed_example():
    rewards = torch.tensor([[1.0], [2.0], [3.0]])
    values = torch.tensor([[0.5], [1.0], [1.5]])
    dones = torch.tensor([[False], [True], [False]])  # the episode ends after step 1
    adv, ret = gae(rewards, values, dones, torch.tensor([2.0]), gamma=0.9, lam=0.8)
    # t=2: 3 + 0.9*2.0 - 1.5 = 3.3; t=1 (episode end): 2 - 1.0 = 1.0; t=0: 1 + 0.9*1.0 - 0.5 + 0.72*1.0
    assert torch.allclose(adv[:, 0], torch.tensor([2.12, 1.0, 3.3]))
    assert torch.allclose(ret[:, 0], torch.tensor([2.62, 2.0, 4.8]))


def test_truncated_steps_bootstrap_from_the_final_observation(tmp_path):
    cfg = _toy_cfg()
    env = ToyReach(4, episode_length=5)
    runner = OnPolicyRunner(cfg, tmp_path / "run", env=env, writer=False)
    runner.rollout()
    st = runner.storage
    gamma, scale = cfg.ppo.gamma, cfg.ppo.reward_scale
    checked = 0
    for t, info in enumerate(env.infos):
        raw = info["reward_terms"]["distance"] * scale
        if "final_obs" not in info:
            assert torch.allclose(st.rewards[t, :, 0], raw)
            continue
        with torch.no_grad():
            boot = gamma * runner.model.value(info["final_obs"])[:, 0]
        truncated = info["episode"]["length"] == env.episode_length
        ids = info["episode"]["env_ids"]
        expect = raw.clone()
        expect[ids[truncated]] += boot[ids[truncated]]
        assert torch.allclose(st.rewards[t, :, 0], expect, atol=1e-6)
        checked += int(truncated.sum())
    assert checked >= 4  # 5-step episodes: every env timed out at least once in 16 steps


# -- learning-rate rule and normalizer -------------------------------------------------------------
def test_adaptive_kl_rule():
    cfg = PPOConfig(kl_target=0.01, lr_min=1e-5, lr_max=1e-2)
    assert adapt_lr(1e-3, 0.03, cfg) == pytest.approx(1e-3 / 1.5)  # above 2 KL*
    assert adapt_lr(1e-3, 0.004, cfg) == pytest.approx(1.5e-3)  # below KL*/2
    assert adapt_lr(1e-3, 0.01, cfg) == 1e-3  # in between: unchanged
    assert adapt_lr(1e-2, 0.0, cfg) == 1e-2 and adapt_lr(1e-5, 1.0, cfg) == 1e-5  # bounds


def test_running_norm_matches_batch_moments():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(1000, 3, generator=g, dtype=torch.float64) * torch.tensor([1.0, 5.0, 0.1]) + 2
    norm = RunningNorm(3, clip=math.inf)
    for chunk in x.split(137):
        norm.update(chunk)
    assert torch.allclose(norm.mean, x.mean(0)) and torch.allclose(norm.var, x.var(0, unbiased=False))
    assert torch.allclose(norm.denormalize(norm(x)), x)


# -- wait training ---------------------------------------------------------------------------------
def test_locked_arm_keeps_its_joints_while_the_other_moves():
    from mixline.envs.registry import make_env
    env = make_env("coffee/grasp_lift", num_envs=4, seed=0, num_threads=1)
    cfg = WaitConfig(phases=(WaitPhase("spoon", ("spoon_arm",)), WaitPhase("both", ("spoon_arm", "cup_arm"))))
    wait = WaitSchedule(cfg, env.task.action_groups, env.action_dim, env.task.passive_actions(), env.device)
    env.reset()
    cup, spoon = env.task.action_groups["cup_arm"], env.task.action_groups["spoon_arm"]
    q0 = env.backend.qpos[:, env.task.q_adr].clone()
    targets0 = env.task.targets.clone()
    g = torch.Generator().manual_seed(1)
    for _ in range(30):
        act, loss = wait.masks(None, 4)
        assert bool((loss[:, cup] == 0).all()) and bool((loss[:, spoon] == 1).all())
        env.step((torch.rand((4, 18), generator=g) * 2 - 1) * act)
    q = env.backend.qpos[:, env.task.q_adr]
    assert torch.equal(env.task.targets[:, cup], targets0[:, cup])
    assert (q[:, cup] - q0[:, cup]).abs().max() < 2e-3  # only servo settling
    assert (q[:, spoon[:7]] - q0[:, spoon[:7]]).abs().max() > 0.1
    env.close()


def test_hold_rule_freezes_the_arm_that_reached_its_subgoal():
    groups = {"a": [0, 1], "b": [2, 3]}
    passive = torch.tensor([False, True, False, False])  # e.g. an auto gripper dim
    wait = WaitSchedule(WaitConfig(), groups, 4, passive, "cpu")
    sub = torch.tensor([[True, False], [True, True], [False, False]])
    act, loss = wait.masks(sub, 3)
    assert act.tolist() == [[0, 0, 1, 1], [1, 1, 1, 1], [1, 1, 1, 1]]
    assert loss.tolist() == [[0, 0, 1, 1], [1, 0, 1, 1], [1, 0, 1, 1]]
    off = WaitSchedule(WaitConfig(mode="off", phases=(WaitPhase("a", ("a",)),)), groups, 4, None, "cpu")
    act, _ = off.masks(sub, 3)
    assert bool((act == 1).all())  # ablation: every arm always acts, no phases


def test_a_task_without_action_groups_acts_and_learns_with_every_action():
    """Locomotion tasks have no arms: every action dim is applied and trained (a mask of zeros
    would leave the robot limp and the policy untrained)."""
    wait = WaitSchedule(WaitConfig(), {}, 3, None, "cpu")
    act, loss = wait.masks(None, 2)
    assert act.tolist() == [[1, 1, 1]] * 2 and loss.tolist() == [[1, 1, 1]] * 2


def test_ppo_on_a_locomotion_task_moves_the_policy(tmp_path):
    from mixline.cli import main

    run_dir = tmp_path / "ant"
    assert main(["train", "--task", "locomotion/ant", "--preset", "smoke", "--run-dir", str(run_dir), "--quiet",
                 "--set", "run.max_iterations=3"]) == 0
    rows = [json.loads(line) for line in (run_dir / "history.jsonl").read_text().splitlines()]
    assert all(r["ppo/kl"] > 0 for r in rows)  # the actor is updated every iteration


def test_phase_advances_on_success_rate_or_budget():
    groups = {"a": [0], "b": [1]}
    cfg = WaitConfig(phases=(WaitPhase("a", ("a",), advance_success=0.5, max_iterations=100),
                             WaitPhase("b", ("b",), max_iterations=3), WaitPhase("ab", ("a", "b"))), window=4)
    w = WaitSchedule(cfg, groups, 2, None, "cpu")
    reached = torch.tensor([[True, False], [False, False], [True, True]])
    w.record(reached, torch.zeros(3, dtype=torch.bool))
    assert not w.advance(0)  # 3 < window episodes
    w.record(reached[:1], torch.zeros(1, dtype=torch.bool))
    assert w.success_rate == 0.75 and w.advance(1) and w.phase_name == "b"
    assert not w.advance(2) and not w.advance(3) and w.advance(4)  # budget of 3 iterations from 2
    assert w.phase_name == "ab" and not w.advance(100)  # the last phase never ends


def test_bad_wait_and_train_config_is_rejected():
    with pytest.raises(ConfigError, match="unknown arm"):
        WaitSchedule(WaitConfig(phases=(WaitPhase("x", ("left_arm",)),)), {"a": [0]}, 1, None, "cpu")
    with pytest.raises(ConfigError, match="ppo.lr"):
        make_config("coffee/grasp_lift", "smoke", ["ppo.lr=-1"])
    with pytest.raises(ConfigError, match="did you mean 'horizon'"):
        make_config("coffee/grasp_lift", "smoke", ["ppo.horizn=8"])
    with pytest.raises(ConfigError, match="unknown section"):
        parse_sets(["algo.lr=1"])
    with pytest.raises(ConfigError, match="unknown preset"):
        make_config("coffee/grasp_lift", "laptop")
    assert parse_sets(["wait=off", "ppo.hidden=[8,8]"]) == {"wait": {"mode": "off"}, "ppo": {"hidden": [8, 8]}}


# -- checkpoints and learning ------------------------------------------------------------------------
def _comparable(rec: dict) -> dict:
    return {k: v for k, v in rec.items() if not k.startswith("perf/") and k != "elapsed_s"}


def test_resume_continues_bit_for_bit(tmp_path):
    cfg = make_config("coffee/grasp_lift", "smoke", ["run.num_envs=4", "run.max_iterations=4",
                                                      "ppo.horizon=8", "run.checkpoint_every=2"])
    straight = OnPolicyRunner(cfg, tmp_path / "a", writer=False)
    straight.train()
    first = OnPolicyRunner(cfg, tmp_path / "b", writer=False)
    for _ in range(2):
        first.train_iteration()
    first.save()
    first.close()
    from mixline.train import checkpoint
    resumed = OnPolicyRunner(cfg, tmp_path / "b", writer=False)
    resumed.load_state_dict(checkpoint.load(tmp_path / "b"))
    resumed.train()
    for k, v in straight.model.state_dict().items():
        assert torch.equal(v, resumed.model.state_dict()[k]), k
    assert [_comparable(r) for r in straight.history] == [_comparable(r) for r in resumed.history]
    assert torch.equal(straight.obs, resumed.obs)
    straight.close()
    resumed.close()


def test_ppo_improves_the_return_on_a_tiny_problem(tmp_path):
    runner = OnPolicyRunner(_toy_cfg(), tmp_path / "toy", env=ToyReach(32), writer=False)
    runner.train()
    returns = [r["rollout/return"] for r in runner.history if "rollout/return" in r]
    first, last = sum(returns[:3]) / 3, sum(returns[-3:]) / 3
    assert last > first + 0.4 * abs(first), (first, last)  # e.g. about -14 -> about -6


def test_per_arm_actors_leave_a_locked_arm_untouched(tmp_path):
    cfg = build("toy/reach", {"run": {"num_envs": 16, "max_iterations": 2},
                              "ppo": {"hidden": [16], "horizon": 8, "epochs": 2, "minibatches": 2, "shared": False,
                                      "actor_per_arm": True},
                              "wait": {"phases": [{"name": "x", "learn": ["x"]}, {"name": "xy", "learn": ["x", "y"]}]}})
    runner = OnPolicyRunner(cfg, tmp_path / "pa", env=ToyReach(16), writer=False)
    before = [[p.detach().clone() for p in a.parameters()] for a in runner.model.actors]
    runner.train()
    after = [list(a.parameters()) for a in runner.model.actors]
    assert any(not torch.equal(b, a) for b, a in zip(before[0], after[0]))  # the learning arm moved
    assert all(torch.equal(b, a) for b, a in zip(before[1], after[1]))  # the locked arm did not
    obs = torch.randn(3, 4)
    mu = runner.model(obs)
    assert mu.shape == (3, 2) and torch.allclose(mu[:, 1:], runner.model.actors[1](runner.model.obs_norm(obs)))


def _lock_cfg(phases: list, iterations: int):
    return build("toy/reach", {"run": {"num_envs": 16, "max_iterations": iterations},
                               "ppo": {"hidden": [16], "horizon": 8, "epochs": 2, "minibatches": 2, "shared": False,
                                       "actor_per_arm": True, "lr": 3e-3},
                               "wait": {"phases": phases}})


def test_end_on_goal_ends_a_phases_episodes_the_step_after_its_learning_arm_reaches_the_goal(tmp_path):
    """wait.end_on_goal: in x's phase (measure: x on target) an episode ends, truncated, at the step
    after x reached the goal; y's flag alone ends nothing, and the last phase ends nothing early."""
    phases = [{"name": "x", "learn": ["x"], "max_iterations": 1, "measure": "grasped"},
              {"name": "xy", "learn": ["x", "y"]}]
    cfg = _lock_cfg(phases, 2)
    cfg = dataclasses.replace(cfg, wait=dataclasses.replace(cfg.wait, end_on_goal=True))
    env = ToyReach(16)
    runner = OnPolicyRunner(cfg, tmp_path / "goal", env=env, writer=False)
    rec = runner.train_iteration()
    steps = env.infos[-8:]
    ended = 0
    for before, after, asked in zip(steps, steps[1:], env.truncates[-7:]):
        goal = before["grasped"][:, 0] & ~before["done"]  # y's flag (column 1) is not x's phase goal
        assert torch.equal(asked, goal) and after["done"][goal].all()  # ended at the next step
        ended += int(goal.sum())
    assert env.truncates[-8] is None  # a rollout's first step: nothing carried over from the last
    assert ended > 0 and rec["wait/goal_ended_episodes"] == ended
    assert runner.wait.phase_name == "xy"
    runner.train_iteration()  # the last phase: no goal ends
    assert all(t is None for t in env.truncates[-8:]) and runner.history[-1]["wait/goal_ended_episodes"] == 0
    runner.close()


def test_an_arm_locked_after_it_learned_stays_bit_identical(tmp_path):
    """The paper's order: x learns first, then x is locked while y learns. x's actor and log-std
    must not move in y's phase, although Adam holds x's moments from its own phase. The shared
    observation normalizer moves while y is held (its actions are zeroed) and waits while x plays its
    frozen policy (new statistics would change what x does)."""
    phases = [{"name": "x", "learn": ["x"], "max_iterations": 2},
              {"name": "y", "learn": ["y"], "max_iterations": 3, "locked": "play"}, {"name": "xy", "learn": ["x", "y"]}]
    runner = OnPolicyRunner(_lock_cfg(phases, 6), tmp_path / "lock", env=ToyReach(16), writer=False)
    for _ in range(2):
        runner.train_iteration()
    assert runner.wait.phase_name == "y"
    assert runner.model.obs_norm.count == 2 * 8 * 16  # two rollouts of 8 steps x 16 envs while y was held
    x_before = [p.detach().clone() for p in runner.model.actors[0].parameters()]
    y_before = [p.detach().clone() for p in runner.model.actors[1].parameters()]
    std_before = runner.model.log_std.detach().clone()
    count = runner.model.obs_norm.count.clone()
    for _ in range(3):
        runner.train_iteration()
    assert runner.wait.phase_name == "xy"
    assert torch.equal(runner.model.obs_norm.count, count)  # the shared normalizer waits too
    assert all(torch.equal(b, a) for b, a in zip(x_before, runner.model.actors[0].parameters()))
    assert runner.model.log_std[0] == std_before[0] and runner.model.log_std[1] != std_before[1]
    assert any(not torch.equal(b, a) for b, a in zip(y_before, runner.model.actors[1].parameters()))
    runner.train_iteration()  # unlocked again: x learns
    assert any(not torch.equal(b, a) for b, a in zip(x_before, runner.model.actors[0].parameters()))
    runner.close()


def test_a_locked_arm_that_plays_applies_its_deterministic_action(tmp_path):
    phases = [{"name": "y", "learn": ["y"], "locked": "play"}]
    env = ToyReach(16)
    runner = OnPolicyRunner(_lock_cfg(phases, 1), tmp_path / "play", env=env, writer=False)
    applied = []
    step = env.step
    env.step = lambda a: (applied.append(a.clone()), step(a))[1]
    runner.rollout()
    mu, sampled = runner.storage.mu, runner.storage.actions
    for t, a in enumerate(applied):
        assert torch.equal(a[:, 0], mu[t][:, 0])  # x: the policy's mean, as the rollout computed it
        assert torch.equal(a[:, 1], sampled[t][:, 1])  # y: its sampled, explored action
    held = OnPolicyRunner(_lock_cfg([{"name": "y", "learn": ["y"]}], 1), tmp_path / "hold", env=ToyReach(16),
                          writer=False)
    assert held.wait.play_mask() is None and runner.wait.play_mask().tolist() == [1.0, 0.0]
    runner.close()
    held.close()


def test_phases_advance_on_the_phase_measure_and_resume_inside_their_phase(tmp_path):
    """A grasp phase counts the task's info["grasped"] of its learning arm, not the lift sub-goal;
    the phase, its start and its episode record travel in the checkpoint."""
    from mixline.train import checkpoint

    class Grasping(ToyReach):  # x "grasps" in every episode, nothing is ever "lifted"
        def step(self, a):
            out = super().step(a)
            info = out[-1]
            info["grasped"] = torch.tensor([[True, False]]).expand(self.num_envs, 2)
            info["subgoal"] = torch.zeros((self.num_envs, 2), dtype=torch.bool)
            return out

    phases = [{"name": "x_grasp", "learn": ["x"], "measure": "grasped", "advance_success": 0.9},
              {"name": "y", "learn": ["y"], "max_iterations": 50}, {"name": "xy", "learn": ["x", "y"]}]
    cfg = _lock_cfg(phases, 8)
    runner = OnPolicyRunner(dataclasses.replace(cfg, wait=dataclasses.replace(cfg.wait, window=16)),
                            tmp_path / "g", env=Grasping(16, episode_length=4), writer=False)
    for _ in range(3):
        runner.train_iteration()
    assert runner.wait.phase_name == "y" and runner.history[0]["rollout/grasped_x"] == 1.0
    runner.save()
    runner.close()
    resumed = OnPolicyRunner(runner.cfg, tmp_path / "g", env=Grasping(16, episode_length=4), writer=False)
    resumed.load_state_dict(checkpoint.load(tmp_path / "g"))
    assert (resumed.wait.phase_name, resumed.wait.phase_start) == ("y", runner.wait.phase_start)
    resumed.close()


def test_evaluation_plays_a_locked_arm_as_training_does():
    """A checkpoint taken in a play phase: mixline eval's actor applies the locked arm's
    deterministic action too (not zero), and the learning arm's."""
    import types

    from mixline.train.actor import PolicyActor
    wait = WaitSchedule(WaitConfig(phases=(WaitPhase("y", ("y",), locked="play"),)), {"x": [0], "y": [1]}, 2, None,
                        "cpu")
    policy = torch.nn.Linear(4, 2)
    policy.obs_dim, policy.action_dim = 4, 2
    obs = torch.randn(3, 4)
    env = types.SimpleNamespace(last_obs=obs, last_info=None, num_envs=3, obs_dim=4, action_dim=2, name="toy",
                                task=types.SimpleNamespace())
    with torch.no_grad():
        assert torch.equal(PolicyActor(env, policy, wait).act(), policy(obs))


def test_a_play_phase_needs_one_actor_per_arm():
    with pytest.raises(ConfigError, match="actor_per_arm"):
        make_config("coffee/grasp_lift", "smoke", ["wait.schedule=paper", "ppo.actor_per_arm=false"])


def test_the_papers_schedule_is_a_preset_key():
    cfg = make_config("coffee/grasp_lift", "cpu", ["wait.schedule=paper"])
    names = [p.name for p in cfg.wait.phase_list]
    assert names == ["spoon_grasp", "cup_grasp", "lift"]
    assert [p.measure for p in cfg.wait.phase_list] == ["grasped", "grasped", "subgoal"]
    assert [p.locked for p in cfg.wait.phase_list][:2] == ["hold", "play"]
    assert [p.max_iterations for p in cfg.wait.phase_list] == [150, 150, 0]  # the last lasts to the end
    longer = make_config("coffee/grasp_lift", "cpu", ["wait.schedule=paper", "wait.grasp_budget=600"])
    assert [p.max_iterations for p in longer.wait.phase_list] == [600, 600, 0]
    with pytest.raises(ConfigError, match="wait.schedule"):
        make_config("coffee/grasp_lift", "cpu", ["wait.schedule=lock"])
    with pytest.raises(ConfigError, match="wait.grasp_budget"):
        make_config("coffee/grasp_lift", "cpu", ["wait.schedule=paper", "wait.grasp_budget=0"])


def test_the_coffee_task_reports_each_arms_grasp_before_its_lift():
    """info["grasped"]: an arm's own object in both fingers; it comes before the lift sub-goal."""
    from mixline.control.expert import CoffeeExpert
    from mixline.envs.registry import make_env
    env = make_env("coffee/grasp_lift", num_envs=4, seed=0, num_threads=1)
    env.reset()
    expert = CoffeeExpert(env)
    first_grasp, first_lift = None, None
    for t in range(400):
        *_, info = env.step(expert.act())
        if first_grasp is None and bool(info["grasped"].all()):
            first_grasp = t
        if first_lift is None and bool(info["subgoal"].all()):
            first_lift = t
    env.close()
    assert first_grasp is not None and first_lift is not None and first_grasp < first_lift


# -- per-arm credit ---------------------------------------------------------------------------------
def _per_arm_update(rewards_y: torch.Tensor):
    """One PPO update of a fresh per-arm model on a fixed random batch whose y-arm rewards are
    `rewards_y`; returns the model."""
    torch.manual_seed(0)
    cfg = PPOConfig(hidden=(16,), shared=False, actor_per_arm=True, credit="per_arm", epochs=2, minibatches=2,
                    max_grad_norm=1e9)  # no global clipping: it would couple the arms' step sizes
    model = cfg.build_model(4, 2, groups=ToyReach.task.action_groups)
    g = torch.Generator().manual_seed(1)
    T, N = 8, 16
    st = RolloutStorage(T, N, 4, 2, "cpu", model.value_dim)
    for t in range(T):
        obs, actions = torch.randn(N, 4, generator=g), torch.randn(N, 2, generator=g)
        mu, values = model.mean_and_value(obs)
        lp = gaussian_log_prob(actions, mu, model.log_std.expand(N, -1), torch.ones(N, 2), model.credit)
        rewards = torch.stack([torch.randn(N, generator=g), rewards_y[t]], 1)
        st.add(obs=obs, actions=actions, loss_mask=torch.ones(N, 2), log_prob=lp.detach(), mu=mu.detach(),
               values=values.detach(), rewards=rewards, dones=torch.zeros(N, dtype=torch.bool))
    ppo = PPO(model, cfg)
    adv, ret = ppo.returns(st, torch.zeros(N, 2))
    ppo.update(st, adv, ret, torch.Generator().manual_seed(2))
    return model


def test_per_arm_credit_trains_each_arm_on_its_own_reward_only():
    a = _per_arm_update(torch.randn(8, 16, generator=torch.Generator().manual_seed(3)))
    b = _per_arm_update(torch.randn(8, 16, generator=torch.Generator().manual_seed(4)))
    # the x actor (and x's log-std) learned the same from both batches: the y rewards never reach it
    assert all(torch.equal(p, q) for p, q in zip(a.actors[0].parameters(), b.actors[0].parameters()))
    assert torch.equal(a.log_std[0], b.log_std[0])
    assert not all(torch.equal(p, q) for p, q in zip(a.actors[1].parameters(), b.actors[1].parameters()))
    assert not torch.equal(a.log_std[1], b.log_std[1])
    assert a.value_dim == 2 and a.value_norm.mean.shape == (2,)


def test_per_arm_credit_learns_and_needs_group_rewards(tmp_path):
    cfg = build("toy/reach", {"run": {"num_envs": 32, "max_iterations": 40, "seed": 0},
                              "ppo": {"hidden": [32, 32], "horizon": 16, "epochs": 4, "minibatches": 2, "lr": 3e-3,
                                      "reward_scale": 0.1, "shared": False, "actor_per_arm": True,
                                      "credit": "per_arm"}})
    runner = OnPolicyRunner(cfg, tmp_path / "credit", env=ToyReach(32), writer=False)
    runner.train()
    returns = [r["rollout/return"] for r in runner.history if "rollout/return" in r]
    first, last = sum(returns[:3]) / 3, sum(returns[-3:]) / 3
    assert last > first + 0.4 * abs(first), (first, last)
    assert runner.storage.rewards.shape == (16, 32, 2)

    class NoSplit(ToyReach):
        def step(self, a):
            out = super().step(a)
            del out[-1]["group_reward"]
            return out

    runner = OnPolicyRunner(cfg, tmp_path / "nosplit", env=NoSplit(4), writer=False)
    with pytest.raises(ValueError, match="group_reward"):
        runner.rollout()
    with pytest.raises(ConfigError, match="ppo.credit"):
        PPOConfig(credit="per_arm").build_model(4, 2, groups=None)


# -- CQL+PPO ----------------------------------------------------------------------------------------
def _cql_storage(g, n=32, T=4):
    st = RolloutStorage(T, n, 4, 2, "cpu")
    for _ in range(T):
        st.add(obs=torch.randn(n, 4, generator=g), actions=torch.randn(n, 2, generator=g), loss_mask=torch.ones(n, 2),
               log_prob=torch.zeros(n, 1), mu=torch.zeros(n, 2), values=torch.zeros(n, 1),
               rewards=torch.randn(n, 1, generator=g), dones=torch.zeros(n, dtype=torch.bool))
    return st


def _value_gap(cfg, updates=20):
    """E_D[V] − E_ρ[V] (normalized) after `updates` PPO updates with offline states D ~ N(3, 1)."""
    torch.manual_seed(0)
    model = cfg.build_model(4, 2)
    ppo = PPO(model, cfg)
    g = torch.Generator().manual_seed(0)
    offline = torch.randn(256, 4, generator=g) + 3.0
    if cfg.cql:
        ppo.offline_obs = offline
    st = _cql_storage(g)
    for _ in range(updates):
        adv, ret = ppo.returns(st, torch.zeros(32, 1))
        stats = ppo.update(st, adv, ret, g)
    with torch.no_grad():
        gap = model.heads(offline)[1].mean() - model.heads(st.obs.reshape(-1, 4))[1].mean()
    return float(gap), stats, ppo


def test_cql_ppo_raises_dataset_values_over_on_policy_ones():
    base = dict(hidden=(32,), epochs=2, minibatches=2, lr=1e-3, lr_schedule="fixed")
    plain, _, _ = _value_gap(PPOConfig(**base))
    cql, stats, _ = _value_gap(PPOConfig(**base, cql=True, cql_target=-100.0, cql_alpha_lr=0.05))
    assert cql > plain + 0.5, (cql, plain)
    assert "cql/gap" in stats and stats["cql/alpha_prime"] > 1.0  # the gap stayed above the target: α′ rose
    assert stats["cql/bound_fraction"] == 1.0  # ... so the constraint bound at every step


def test_cql_ppo_with_the_compiled_loss_learns_what_the_eager_one_learns():
    """ppo.compile with CQL+PPO (the cpu preset's combination): the dual step on α′ comes after the
    loss's backward, which a compiled graph may compute from log α′ itself (stepping α′ first made
    the backward fail on a tensor modified in place)."""
    base = dict(hidden=(16,), epochs=2, minibatches=2, lr=1e-3, lr_schedule="fixed", cql=True, cql_target=-100.0,
                cql_alpha_lr=0.05)
    eager, eager_stats, _ = _value_gap(PPOConfig(**base), updates=3)
    fast, fast_stats, _ = _value_gap(PPOConfig(**base, compile=True), updates=3)
    assert fast == pytest.approx(eager, rel=1e-4, abs=1e-5)
    assert fast_stats["cql/alpha_prime"] == pytest.approx(eager_stats["cql/alpha_prime"], rel=1e-5)
    assert eager_stats["cql/alpha_prime"] > 1.0  # the constraint bound: α′ moved


def test_cql_ppo_dual_lowers_alpha_prime_below_the_target_and_uses_own_rollouts(tmp_path):
    _, stats, ppo = _value_gap(PPOConfig(hidden=(16,), epochs=1, minibatches=1, cql=True, cql_target=100.0,
                                         cql_alpha_lr=0.05), updates=5)
    assert stats["cql/alpha_prime"] < 1.0  # gap far below the target: α′ decays toward 0
    assert stats["cql/bound_fraction"] == 0.0  # and the constraint never bound
    cfg = build("toy/reach", {"run": {"num_envs": 8, "max_iterations": 3},
                              "ppo": {"hidden": [16], "horizon": 4, "epochs": 1, "minibatches": 1, "cql": True,
                                      "cql_memory": 2}})
    runner = OnPolicyRunner(cfg, tmp_path / "own", env=ToyReach(8), writer=False)
    runner.train()
    assert len(runner.ppo.memory) == 2 and runner.ppo.memory[0].shape == (32, 4)  # D = the last 2 rollouts
    assert "cql/gap" in runner.history[-1] and "cql/gap" not in runner.history[0]  # no D before the first rollout


def test_cql_ppo_value_of_off_policy_states_stays_bounded_once_the_constraint_holds():
    # D far from ρ and nothing fitting V on D: the linear Lagrangian raised V(D) without bound (the
    # coffee ablation diverged to gaps of −5e4); penalising only the violation stops at the target.
    cfg = PPOConfig(hidden=(32,), epochs=2, minibatches=2, lr=3e-3, lr_schedule="fixed", cql=True, cql_target=0.0,
                    cql_alpha_lr=1e-4)  # α′ stays ≈ 1 throughout, as a slow dual does in practice
    gap, stats, _ = _value_gap(cfg, updates=150)
    assert -2.0 < -gap < 0.5, gap  # E_ρV − E_DV ends near τ = 0, not far below it
    assert 0.9 < stats["cql/alpha_prime"] <= 1.02
    linear, _, _ = _value_gap(dataclasses.replace(cfg, cql_penalty="linear"), updates=150)
    assert linear > 20.0, linear  # the literal Lagrangian keeps raising V(D) (measured: 61)
    with pytest.raises(ConfigError, match="ppo.cql_penalty"):
        PPOConfig(cql_penalty="hinge").validate()


def _cpu_preset_updates(sets: list[str], updates: int = 2):
    """The cpu preset's model and PPO update on a synthetic coffee-shaped batch, `updates` times."""
    from mixline.bench.ppo_learner import ACTION_DIM, OBS_DIM, synthetic_storage
    from mixline.tasks.coffee.task import CoffeeTask
    # the fixed learning rate of the from-scratch stages (insert, stir): an adaptive rate would shrink
    # the second update below what `moved` checks
    cfg = make_config("coffee/grasp_lift", "cpu", ["ppo.lr_schedule=fixed", *sets])
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(0)
    model = cfg.ppo.build_model(OBS_DIM, ACTION_DIM, groups=CoffeeTask.action_groups)
    ppo = PPO(model, cfg.ppo)
    st = synthetic_storage(cfg, cfg.run.num_envs, g, model.value_dim)
    adv, ret = ppo.returns(st, torch.zeros(cfg.run.num_envs, model.value_dim))
    stats = [ppo.update(st, adv, ret, g) for _ in range(updates)]
    return [p.detach().clone() for p in model.parameters()], stats[-1]


def test_fused_and_compiled_update_learns_what_the_reference_update_learns():
    """Adam's fused kernel and the torch.compile'd loss change speed, not learning: after two full
    updates of the cpu preset (40 minibatch steps) the parameters match the reference path (the
    per-parameter Adam loop, eager loss) within float32 rounding, and so do the logged statistics."""
    ref, ref_stats = _cpu_preset_updates(["ppo.fused_optimizer=false", "ppo.compile=false"])
    fast, fast_stats = _cpu_preset_updates(["ppo.fused_optimizer=true", "ppo.compile=true"])
    assert max(float((a - b).abs().max()) for a, b in zip(ref, fast)) < 1e-5
    moved = max(float((a - b).abs().max())
                for a, b in zip(ref, _cpu_preset_updates(["ppo.fused_optimizer=false"], 1)[0]))
    assert moved > 1e-3  # the second update changed the parameters by far more than the tolerance
    for k, v in ref_stats.items():
        assert fast_stats[k] == pytest.approx(v, rel=1e-4, abs=1e-6), k


def test_minibatches_are_the_rows_of_each_key_that_per_key_indexing_gives():
    """The packed gather (one index per minibatch) hands the loss exactly the tensors that indexing
    each key with the same permutation gives, epoch after epoch, bit for bit."""
    cfg = PPOConfig(epochs=3, minibatches=4)
    ppo = PPO(cfg.build_model(4, 2), cfg)
    g = torch.Generator().manual_seed(3)
    n = 40
    widths = {"obs": 4, "actions": 2, "loss_mask": 2, "log_prob": 1, "mu": 2, "advantages": 1, "target_n": 1,
              "old_value_n": 1}
    data = {k: torch.randn(n, w, generator=g) for k, w in widths.items()}
    data["rewards"] = torch.randn(n, 1, generator=g)  # not read by the loss: not gathered
    got = list(ppo.minibatches(data, torch.Generator().manual_seed(7)))
    ref_g = torch.Generator().manual_seed(7)
    want = []
    for _ in range(cfg.epochs):
        perm = torch.randperm(n, generator=ref_g)
        want += [{k: v[perm[s:s + 10]] for k, v in data.items() if k != "rewards"} for s in range(0, 40, 10)]
    assert len(got) == len(want) == 12
    for a, b in zip(got, want):
        assert a.keys() == b.keys()
        assert all(torch.equal(a[k], b[k]) and a[k].shape == b[k].shape for k in a)
