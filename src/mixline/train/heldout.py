"""Held-out evaluation during training: what selects a stage policy and stops its training.

Every `run.eval_every` iterations the current deterministic policy (the Gaussian mean, the
in-episode wait rule as trained) plays `run.eval_episodes` episodes on an env of its own: the same
fixed start states each time (home starts for stage 1, `run.eval_bank` for stages 2 and 3), drawn
from `run.eval_seed`, a seed training never uses; episodes end at success or time-out. The
runner keeps the best policy by this figure and stops once it reaches `run.eval_target`
`run.eval_consecutive` times in a row. Training's rolling success is logged but decides nothing.
"""
from __future__ import annotations

import torch

from mixline.config import ConfigError

EVAL_SEED_OFFSET = 100_003  # default held-out seed: run.seed + this (training draws from run.seed + k)


def eval_seed(run_cfg) -> int:
    return run_cfg.eval_seed if run_cfg.eval_seed is not None else run_cfg.seed + EVAL_SEED_OFFSET


def heldout_env_config(task: str, env_cfg: dict, bank: str) -> dict:
    """The training env's config without its training aids: episodes end at success, no starts
    along expert episodes, stages 2 and 3 from the held-out bank, and no compiled step (an eval
    every few dozen iterations does not repay the compilation)."""
    kw = {k: v for k, v in env_cfg.items() if k not in ("state_bank_fraction", "state_bank", "compiled")}
    if task.startswith("coffee/"):
        kw.update(terminate_on_success=True, truncate_on_success=False)
    if task.split("/")[-1] in ("insert", "stir"):
        if not bank:
            raise ConfigError(f"{task} is evaluated on held-out start states: set run.eval_bank=FILE (a state "
                              "bank the training bank does not contain), or run.eval_every=0")
        kw["state_bank"] = bank
    return kw


class HeldOutEval:
    def __init__(self, cfg, device, num_threads: int | None = None):
        from mixline.envs.registry import make_env
        r = cfg.run
        self.cfg, self.seed, self.episodes = cfg, eval_seed(r), r.eval_episodes
        if self.seed == r.seed:
            raise ConfigError(f"run.eval_seed must differ from the training seed {r.seed}")
        kw = heldout_env_config(cfg.task, cfg.env, r.eval_bank)
        if num_threads:
            kw["num_threads"] = num_threads
        self.env = make_env(cfg.task, num_envs=min(r.num_envs, r.eval_episodes), seed=self.seed, device=device, **kw)

    def success(self, model, wait_state: dict) -> float:
        """Success rate of `model`'s deterministic policy over the held-out episodes."""
        from mixline.algos.wait import WaitSchedule
        from mixline.evaluation import run_episodes
        from mixline.train.actor import PolicyActor
        from mixline.train.export import DeterministicPolicy
        env, task = self.env, self.env.task
        wait = WaitSchedule(self.cfg.wait, task.action_groups, env.action_dim, task.passive_actions(), env.device)
        wait.load_state_dict({**wait_state, "recent": []})
        env.seed(self.seed)  # the same start states at every evaluation
        was_training = model.training
        model.eval()
        try:
            with torch.no_grad():
                run = run_episodes(env, PolicyActor(env, DeterministicPolicy(model), wait), self.episodes)
        finally:
            model.train(was_training)
        return sum(run.success) / max(1, run.episodes)

    def close(self) -> None:
        self.env.close()
