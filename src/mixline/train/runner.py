"""`OnPolicyRunner`: rollouts on a batched env, PPO updates, wait schedule, logging, checkpoints.

One iteration = `ppo.horizon` env steps on all envs, then one PPO update. Everything random draws
from explicit generators (env resets: the env's; actions and minibatches: the runner's), and the
checkpoint holds them with the model, optimizer, normalizers, env state and wait phase, so a
resumed run repeats an uninterrupted one bit-for-bit on CPU.
"""
from __future__ import annotations

import signal
import time
from collections import deque
from pathlib import Path

import torch

from mixline import distributed
from mixline.algos.networks import gaussian_log_prob
from mixline.algos.ppo import DEMONSTRATIONS, PPO
from mixline.algos.storage import RolloutStorage
from mixline.algos.wait import WaitSchedule, current_subgoal
from mixline.train import checkpoint
from mixline.train.config import TrainConfig
from mixline.train.runlog import RunLog, stop_on_signals

NO_BEST = {"success": -1.0, "iteration": 0}  # no held-out evaluation yet
DEMO_STATES = "cql_demonstration_states.pt"  # where a run keeps them


def make_train_env(cfg: TrainConfig, num_envs: int | None = None, seed: int | None = None):
    """The training env; under torch.distributed each rank's batch is seeded with seed + rank."""
    from mixline.envs.registry import make_env
    env_kw = {**cfg.env, "group_rewards": True} if cfg.ppo.credit == "per_arm" else cfg.env
    return make_env(cfg.task, num_envs=num_envs or cfg.run.num_envs,
                    seed=cfg.run.seed + distributed.rank() if seed is None else seed,
                    device=distributed.local_device(cfg.run.device), **env_kw)


class OnPolicyRunner:
    def __init__(self, cfg: TrainConfig, run_dir, log=None, writer=True, env=None):
        """`env`: an already built batched env (e.g. a user's own task) instead of `cfg.task`'s."""
        self.cfg = cfg
        self.run_dir = Path(run_dir)
        self.log = log or (lambda msg: None)
        torch.manual_seed(cfg.run.seed)  # model initialization
        self.env = env = env if env is not None else make_train_env(cfg)
        self.device = env.device
        self.model = cfg.ppo.build_model(env.obs_dim, env.action_dim, groups=env.task.action_groups).to(self.device)
        distributed.broadcast_module(self.model)  # every rank starts from rank 0's parameters
        self.ppo = PPO(self.model, cfg.ppo)
        # the rollout's policy and value evaluation (ppo.compile: one compiled graph for the batch)
        self._act = (torch.compile(self.model.mean_and_value, dynamic=False) if cfg.ppo.compile
                     else self.model.mean_and_value)
        if cfg.ppo.cql and cfg.ppo.cql_dataset not in ("", DEMONSTRATIONS):  # CQL+PPO: D = the dataset's states
            from mixline.data.dataset import load_flat
            flat = load_flat(cfg.ppo.cql_dataset, obs_dim=env.obs_dim)
            self.ppo.offline_obs = torch.as_tensor(flat["observations"], device=self.device)
        self.generator = torch.Generator(device=self.device).manual_seed(cfg.run.seed + 1 + 7919 * distributed.rank())
        task = env.task
        self.wait = WaitSchedule(cfg.wait, task.action_groups, env.action_dim, task.passive_actions(), self.device)
        self.storage = RolloutStorage(cfg.ppo.horizon, env.num_envs, env.obs_dim, env.action_dim, self.device,
                                      self.model.value_dim)
        n, g = env.num_envs, len(task.action_groups)
        self.reached = torch.zeros((n, g), dtype=torch.bool, device=self.device)
        self.subgoal: torch.Tensor | None = None
        self.iteration = 0
        self.env_steps = 0
        self.elapsed_s = 0.0
        self.history: list[dict] = []
        self.recent_success: deque[bool] = deque(maxlen=cfg.run.success_window)
        self.obs = env.reset()
        self.runlog = RunLog(self.run_dir, tensorboard=writer)
        self.heldout = None  # built at the first evaluation (an env of its own)
        self.best = dict(NO_BEST)  # the held-out best: checkpoints/best.pt
        self.eval_streak = 0  # evaluations in a row at or above run.eval_target
        self.warm_start: dict | None = None  # what `clone_expert` did, if it ran

    def clone_expert(self) -> dict:
        """The `warm_start` section's behaviour cloning of the scripted expert (before iteration 1)."""
        from mixline.train.warm_start import DEMO_SEED_OFFSET, clone_expert
        if self.iteration:
            raise RuntimeError("the warm start comes before the first iteration")
        self.warm_start, demo_obs = clone_expert(self.model, self.cfg.task, self.cfg.env, self.cfg.warm_start,
                                                 self.cfg.run.seed + DEMO_SEED_OFFSET, self.device, self.log)
        if self.cfg.ppo.cql and self.cfg.ppo.cql_dataset == DEMONSTRATIONS:
            # kept beside the checkpoints (written once; a resumed run reads them back)
            checkpoint.save_raw(self.run_dir / DEMO_STATES, {"observations": demo_obs.cpu()})
            self.ppo.offline_obs = demo_obs
        distributed.broadcast_module(self.model)
        self.elapsed_s += self.warm_start["wall_s"]  # the stage's wall-clock includes its warm start
        if self.cfg.run.eval_every:  # what the clone alone achieves (recorded; it selects nothing)
            t0 = time.perf_counter()
            self.warm_start["heldout_success"] = self._heldout_success()
            self.elapsed_s += time.perf_counter() - t0
            self.log(f"warm start: held-out success of the clone {self.warm_start['heldout_success']:.3f}")
        return self.warm_start

    # -- checkpoints ------------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {"config": self.cfg.to_dict(), "task": self.cfg.task, "iteration": self.iteration,
                "env_steps": self.env_steps, "elapsed_s": self.elapsed_s, "model": self.model.state_dict(),
                "optimizer": self.ppo.optimizer.state_dict(), "lr": self.ppo.lr,
                "generator": self.generator.get_state(), "rng": checkpoint.rng_state(),
                "wait": self.wait.state_dict(), "env": self.env.state_dict(), "obs": self.obs.clone(),
                "reached": self.reached.clone(), "subgoal": None if self.subgoal is None else self.subgoal.clone(),
                "recent_success": list(self.recent_success), "history": self.history,
                "skipped_steps": self.ppo.skipped_steps, "cql": self.ppo.cql_state_dict(),
                "best": dict(self.best), "eval_streak": self.eval_streak, "warm_start": self.warm_start,
                "model_spec": {"obs_dim": self.env.obs_dim, "action_dim": self.env.action_dim,
                               "action_groups": dict(self.env.task.action_groups)}}

    def load_state_dict(self, d: dict) -> None:
        self.model.load_state_dict(d["model"])
        self.ppo.optimizer.load_state_dict(d["optimizer"])
        self.ppo.lr = d["lr"]
        self.ppo.skipped_steps = d.get("skipped_steps", 0)
        self.ppo.load_cql_state_dict(d.get("cql", {}))
        self.generator.set_state(d["generator"])
        checkpoint.set_rng_state(d["rng"])
        self.wait.load_state_dict(d["wait"])
        self.env.load_state_dict(d["env"])
        self.obs = d["obs"].clone()
        self.reached = d["reached"].clone()
        self.subgoal = None if d["subgoal"] is None else d["subgoal"].clone()
        self.recent_success.clear()
        self.recent_success.extend(d["recent_success"])
        self.history = list(d["history"])
        self.iteration, self.env_steps, self.elapsed_s = d["iteration"], d["env_steps"], d["elapsed_s"]
        self.best = dict(d.get("best", NO_BEST))
        self.eval_streak = int(d.get("eval_streak", 0))
        self.warm_start = d.get("warm_start")
        if self.cfg.ppo.cql and self.cfg.ppo.cql_dataset == DEMONSTRATIONS:
            self.ppo.offline_obs = self._demo_states()

    def _demo_states(self) -> torch.Tensor:
        path = self.run_dir / DEMO_STATES
        if not path.exists():
            raise FileNotFoundError(f"CQL+PPO's D (ppo.cql_dataset: {DEMONSTRATIONS}) is missing: {path}")
        return checkpoint.load_raw(path)["observations"].to(self.device)

    def save(self, name: str = "latest") -> Path | None:
        """Rank 0 writes; under torch.distributed the others' env states are not saved (a resumed
        distributed run restarts their episodes: it is not bit-exact)."""
        if not distributed.is_main():
            return None
        return checkpoint.save(self.run_dir / "checkpoints" / f"{name}.pt", self.state_dict())

    # -- rollout ----------------------------------------------------------------------------
    @torch.no_grad()
    def rollout(self) -> dict:
        cfg, env, model, st = self.cfg.ppo, self.env, self.model, self.storage
        st.clear()
        n = env.num_envs
        term_sums: dict[str, torch.Tensor] = {}
        episodes = {"return": [], "length": [], "success": [], "reached": [], "failure": [], "bank_start": []}
        sim_s = 0.0
        faults = 0
        obs = self.obs
        log_std = model.log_std.expand(n, -1)
        std = log_std.exp()
        play = self.wait.play_mask()  # locked arms that play their frozen policy's deterministic action
        measure = self.wait.measure  # the per-arm flag the phase's success counts
        end = None  # envs whose phase goal holds: wait.end_on_goal ends their episodes at this step
        goal_ends = 0
        for _ in range(cfg.horizon):
            act_mask, loss_mask = self.wait.masks(self.subgoal, n)
            mu, value = self._act(obs)
            actions = mu + std * torch.randn(mu.shape, generator=self.generator, device=self.device)
            log_prob = gaussian_log_prob(actions, mu, log_std, loss_mask, model.credit)
            applied = actions * act_mask if play is None else actions * act_mask + mu.clamp(-1.0, 1.0) * play
            t0 = time.perf_counter()
            next_obs, reward, terminated, truncated, info = env.step(applied) if end is None else env.step(applied, end)
            sim_s += time.perf_counter() - t0
            reward = self._credited(reward, info) * cfg.reward_scale
            done = info["done"]
            if "physics_fault" in info:
                faults += int(info["physics_fault"].sum())
            if "final_obs" in info and bool(truncated.any()):
                # time-out bootstrap: a truncated episode would have continued
                reward = reward + cfg.gamma * self._act(info["final_obs"])[1] * truncated[:, None]
            st.add(obs=obs, actions=actions, loss_mask=loss_mask, log_prob=log_prob, mu=mu, values=value,
                   rewards=reward, dones=done)
            for k, v in info["reward_terms"].items():
                term_sums[k] = term_sums[k] + v.sum() if k in term_sums else v.sum()
            sub = info.get(measure)
            if sub is not None:
                self.reached |= sub
            if "episode" in info:
                ep, ids = info["episode"], info["episode"]["env_ids"]
                episodes["return"].append(ep["return"])
                episodes["length"].append(ep["length"])
                episodes["success"].append(ep["success"])
                episodes["reached"].append(self.reached[ids].clone())
                fails = [v[ids] for k, v in info.items() if k.startswith("failure/")]
                episodes["failure"].append(torch.stack(fails, 1) if fails else torch.zeros((len(ids), 0)))
                if "bank_start" in info:  # episodes begun from a state bank mixed with home starts
                    episodes["bank_start"].append(info["bank_start"][ids])
                self.reached[ids] = False
            self.subgoal = current_subgoal(info)
            if end is not None:
                goal_ends += int((end & info["done"]).sum())
            end = self.wait.goal_reached(info)
            obs = next_obs
        self.obs = obs
        last_values = self._act(obs)[1]
        ep = {k: torch.cat(v) for k, v in episodes.items() if v}
        steps = cfg.horizon * n
        return {"last_values": last_values, "episodes": ep, "sim_s": sim_s, "faults": faults, "measure": measure,
                "goal_ends": goal_ends,
                "terms": {k: float(v) / steps for k, v in term_sums.items()},
                "failure_names": [k.split("/", 1)[1] for k in info if k.startswith("failure/")]}

    def _credited(self, reward: torch.Tensor, info: dict) -> torch.Tensor:
        """(N, value_dim) rewards: the team reward, or each arm's share (per-arm credit)."""
        if self.model.value_dim == 1:
            return reward[:, None]
        split = info.get("group_reward")
        if split is None or split.shape != (reward.shape[0], self.model.value_dim):
            raise ValueError(f"ppo.credit: per_arm needs the env to report info['group_reward'] of shape "
                             f"(num_envs, {self.model.value_dim}) (coffee tasks: env.group_rewards=true)")
        return split

    # -- training ---------------------------------------------------------------------------
    def _learn_threads(self) -> int:
        from mixline.sim.cpu import default_threads
        return self.cfg.run.learn_threads or default_threads()

    def train_iteration(self) -> dict:
        t0 = time.perf_counter()
        torch.set_num_threads(1)  # rollouts: small tensors; the physics threads own the cores
        ro = self.rollout()
        t1 = time.perf_counter()
        torch.set_num_threads(self._learn_threads())
        adv, ret = self.ppo.returns(self.storage, ro["last_values"])
        # after a warm start the critic learns alone first: advantages from an untrained critic
        # took the cloned policy apart within 40 iterations (docs/notebook/2026-12-18.md)
        train_actor = self.warm_start is None or self.iteration >= self.cfg.warm_start.critic_iterations
        stats = self.ppo.update(self.storage, adv, ret, self.generator, train_actor=train_actor,
                                frozen=self.wait.frozen_columns)
        self.ppo.remember(self.storage.obs)  # CQL+PPO without a dataset: D = earlier rollouts
        # A cloned actor keeps the input statistics it was fitted with, and so does a locked arm that
        # plays its frozen policy (the normalizer is shared: new statistics would change what it does).
        # A held arm's actions are zeroed, so its phase moves them: kept at their initial statistics
        # through the spoon arm's phase, from a random policy the spoon arm grasped in 2% of episodes
        # after 600 iterations (seed 41, docs/notebook/2026-12-24.md).
        if self.warm_start is None and self.wait.play_mask() is None:
            self.model.obs_norm.update(self.storage.obs)  # the next rollout and update see the new statistics
        t2 = time.perf_counter()
        self.iteration += 1
        self.env_steps += self.storage.horizon * self.env.num_envs * distributed.world_size()
        self.elapsed_s += t2 - t0
        ep = ro["episodes"]
        bank_start = ep.pop("bank_start", None)
        if bank_start is not None:
            # Success rates (and the stop rule) count home starts only: a bank start near the goal
            # would inflate them.
            ep = {k: v[~bank_start] for k, v in ep.items()} if bool((~bank_start).any()) else {}
        record = {"iteration": self.iteration, "env_steps": self.env_steps, "elapsed_s": round(self.elapsed_s, 3),
                  "wait/phase": self.wait.phase, "wait/phase_name": self.wait.phase_name}
        if ep:
            self.wait.record(ep["reached"], ep["success"])
            self.recent_success.extend(bool(x) for x in ep["success"].tolist())
            record.update({"rollout/episodes": int(ep["success"].numel()),
                           "rollout/return": float(ep["return"].mean()),
                           "rollout/length": float(ep["length"].float().mean()),
                           "rollout/success": float(ep["success"].float().mean())})
            for k, name in enumerate(self.env.task.action_groups):  # the phase's per-arm measure
                record[f"rollout/{ro['measure']}_{name}"] = float(ep["reached"][:, k].float().mean())
            for k, name in enumerate(ro["failure_names"]):
                record[f"failure/{name}"] = float(ep["failure"][:, k].float().mean())
        if bank_start is not None:
            record["rollout/bank_episodes"] = int(bank_start.sum())
        record["rollout/success_rolling"] = (sum(self.recent_success) / len(self.recent_success)
                                             if self.recent_success else 0.0)
        record["wait/phase_success"] = self.wait.success_rate
        if self.cfg.wait.end_on_goal:
            record["wait/goal_ended_episodes"] = ro["goal_ends"]  # home and bank starts
        record.update({f"reward/{k}": v for k, v in ro["terms"].items()})
        record.update(stats)
        record["ppo/std"] = self.model.std.mean().item()
        record["faults/physics"] = ro["faults"]  # worlds reset after a physics fault this iteration
        record["faults/physics_total"] = getattr(self.env, "physics_faults", 0)
        record["faults/skipped_updates_total"] = self.ppo.skipped_steps
        total = t2 - t0
        record.update({"perf/env_steps_per_s": self.storage.horizon * self.env.num_envs / total,
                       "perf/sim_fraction": ro["sim_s"] / total, "perf/learn_fraction": (t2 - t1) / total,
                       "perf/iteration_s": total})
        advanced = self.wait.advance(self.iteration - 1)
        if distributed.enabled():  # rank 0's schedule decides for all
            self.wait.load_state_dict(distributed.broadcast_object(self.wait.state_dict()))
            advanced = distributed.broadcast_object(advanced)
        if advanced:
            self.log(f"iteration {self.iteration}: wait phase -> {self.wait.phase_name}")
            self.reached[:] = False  # running episodes count the new phase's measure from here
        self.history.append(record)
        r = self.cfg.run
        if r.eval_every and self.iteration % r.eval_every == 0:
            self._evaluate_heldout(record)
        return record

    # -- held-out evaluation ----------------------------------------------------------------
    def _evaluate_heldout(self, record: dict) -> None:
        """Evaluates the current policy on the held-out starts (in `record`); keeps the best."""
        r = self.cfg.run
        t0 = time.perf_counter()
        success = self._heldout_success()
        self.eval_streak = self.eval_streak + 1 if r.eval_target and success >= r.eval_target else 0
        spent = time.perf_counter() - t0
        self.elapsed_s += spent  # wall-clock budgets include the evaluations
        record.update({"eval/success": success, "eval/streak": self.eval_streak, "eval/s": spent})
        if r.keep_heldout_policies and distributed.is_main():
            checkpoint.save_policy(self.run_dir / "checkpoints" / "heldout" / f"iter_{self.iteration:06d}.pt",
                                   self.state_dict())
        if success > self.best["success"]:
            self.best = {"success": success, "iteration": self.iteration, "env_steps": self.env_steps}
            self.save("best")
        record["eval/best"] = self.best["success"]
        self.log(f"iteration {self.iteration}: held-out success {success:.3f} (best {self.best['success']:.3f} "
                 f"at {self.best['iteration']})")

    def _heldout_success(self) -> float:
        from mixline.train.heldout import HeldOutEval
        torch.set_num_threads(1)
        if self.heldout is None:
            self.heldout = HeldOutEval(self.cfg, self.device, self.env.backend.num_threads)
        return distributed.broadcast_object(self.heldout.success(self.model, self.wait.state_dict())
                                            if distributed.is_main() else None)

    def selected_state(self) -> dict:
        """The policy the run stands for: the held-out best when evaluations ran, else the last."""
        path = self.run_dir / "checkpoints" / "best.pt"
        if self.best["success"] >= 0 and path.is_file():
            return checkpoint.load(path)
        return self.state_dict()

    def done_reason(self) -> str | None:
        r = self.cfg.run
        if self.iteration >= r.max_iterations:
            return "max_iterations"
        if r.max_minutes and self.elapsed_s >= 60 * r.max_minutes:
            return "max_minutes"
        final_phase = self.wait.phase == len(self.wait.phases) - 1
        if r.eval_every:  # the held-out evaluation decides; training success does not
            return "eval_target" if r.eval_target and final_phase and self.eval_streak >= r.eval_consecutive else None
        if (r.stop_success and final_phase and len(self.recent_success) >= r.success_window
                and sum(self.recent_success) / len(self.recent_success) >= r.stop_success):
            return "stop_success"
        return None

    def train(self, progress=None) -> str:
        """Iterate until a stop condition; checkpoints every run.checkpoint_every iterations and at
        the end. SIGINT/SIGTERM finish the current iteration, save and stop ("interrupted"); a
        second SIGINT stops at once (the last periodic checkpoint stands). Returns the stop reason."""
        main = distributed.is_main()  # only rank 0 writes logs and checkpoints
        if main:
            self.runlog.start(self.cfg.to_dict(), self.history)

        def announce(signum):
            self.log(f"signal {signal.Signals(signum).name}: finishing iteration {self.iteration + 1}, then saving")

        with stop_on_signals(announce) as stop:
            reason = distributed.broadcast_object(self.done_reason())
            try:
                while reason is None:
                    rec = self.train_iteration()
                    if main:
                        self.runlog.append(rec, step=rec["env_steps"], purge_step=self.iteration, skip="iteration")
                    if progress is not None:
                        progress(rec)
                    if self.iteration % self.cfg.run.checkpoint_every == 0:
                        self.save()
                    reason = distributed.agreed_stop(stop["signal"] is not None, self.done_reason())
            except KeyboardInterrupt:
                # mid-iteration state cannot be resumed exactly: the last periodic checkpoint stands
                return "interrupted"
            finally:
                self.runlog.flush()
        self.save()
        return reason

    def ranks_in_sync(self) -> bool:
        """Whether every rank holds the same parameters (always True in one process)."""
        return distributed.in_sync(self.model.parameters())

    def close(self) -> None:
        self.runlog.close()
        self.env.close()
        if self.heldout is not None:
            self.heldout.close()
