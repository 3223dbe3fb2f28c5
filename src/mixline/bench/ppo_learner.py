"""PPO learner throughput on a fixed synthetic batch, and where a real training run spends its time.

`update`: one PPO update (epochs x minibatches) on a random batch shaped like the preset's
rollout (horizon x num_envs samples of the task's obs/action sizes), timed over repeats, for each
torch thread count; samples/s counts samples x epochs (rsl_rl's convention). `training`: a short
real run of the preset, with the fraction of wall-clock spent stepping the env, in the PPO update,
and in the rest (policy inference, bookkeeping)."""
from __future__ import annotations

import statistics
import tempfile
import time

import torch

from mixline.algos.ppo import PPO
from mixline.algos.storage import RolloutStorage
from mixline.bench.env_throughput import machine_info
from mixline.train.config import make_config

OBS_DIM, ACTION_DIM = 74, 18  # coffee tasks


def synthetic_storage(cfg, num_envs: int, generator: torch.Generator, value_dim: int) -> RolloutStorage:
    st = RolloutStorage(cfg.ppo.horizon, num_envs, OBS_DIM, ACTION_DIM, "cpu", value_dim)
    T, N, K = cfg.ppo.horizon, num_envs, value_dim
    r = lambda *s: torch.randn((T, N, *s), generator=generator)
    obs, actions, mu, values, rewards, log_prob = r(OBS_DIM), r(ACTION_DIM), 0.1 * r(ACTION_DIM), r(K), r(K), r(K) - 20
    dones = torch.rand((T, N), generator=generator) < 0.01
    for t in range(T):
        st.add(obs=obs[t], actions=actions[t], loss_mask=torch.ones(N, ACTION_DIM), log_prob=log_prob[t],
               mu=mu[t], values=values[t], rewards=rewards[t], dones=dones[t])
    return st


def time_update(cfg, num_envs: int, threads: int, repeats: int, seed: int = 0) -> dict:
    torch.set_num_threads(threads)
    torch.manual_seed(seed)
    g = torch.Generator().manual_seed(seed)
    from mixline.tasks.coffee.task import CoffeeTask
    model = cfg.ppo.build_model(OBS_DIM, ACTION_DIM, groups=CoffeeTask.action_groups)
    ppo = PPO(model, cfg.ppo)
    st = synthetic_storage(cfg, num_envs, g, model.value_dim)
    adv, ret = ppo.returns(st, torch.zeros(num_envs, model.value_dim))
    ppo.update(st, adv, ret, g)  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        ppo.update(st, adv, ret, g)
        times.append(time.perf_counter() - t0)
    med = statistics.median(times)
    samples = cfg.ppo.horizon * num_envs
    return {"threads": threads, "update_s_median": round(med, 4), "update_s_all": [round(t, 4) for t in times],
            "samples_per_s": round(samples * cfg.ppo.epochs / med, 1)}


def time_training(cfg, iterations: int) -> dict:
    from mixline.train.runner import OnPolicyRunner
    with tempfile.TemporaryDirectory(prefix="mixline_bench_ppo_") as tmp:
        runner = OnPolicyRunner(cfg, tmp, writer=False)
        try:
            recs = [runner.train_iteration() for _ in range(iterations)]
        finally:
            runner.close()
    recs = recs[1:] if len(recs) > 1 else recs  # the first iteration pays one-off costs
    mean = lambda k: round(statistics.fmean(r[k] for r in recs), 4)
    sim, learn = mean("perf/sim_fraction"), mean("perf/learn_fraction")
    return {"iterations_timed": len(recs), "sim_fraction": sim, "learn_fraction": learn,
            "other_fraction": round(1 - sim - learn, 4), "env_steps_per_s": mean("perf/env_steps_per_s"),
            "iteration_s": mean("perf/iteration_s")}


def run_benchmark(task: str, preset: str, sets: list[str], threads: list[int], repeats: int,
                  train_iterations: int, log=None) -> dict:
    cfg = make_config(task, preset, sets)
    n = cfg.run.num_envs
    out = {"task": task, "preset": preset, "sets": sets, "num_envs": n, "horizon": cfg.ppo.horizon,
           "epochs": cfg.ppo.epochs, "minibatches": cfg.ppo.minibatches, "hidden": list(cfg.ppo.hidden),
           "shared": cfg.ppo.shared, "machine": machine_info(), "update": []}
    for t in threads:
        if log:
            log(f"PPO update on a synthetic {cfg.ppo.horizon}x{n} batch, {t} thread(s)")
        out["update"].append(time_update(cfg, n, t, repeats))
    if train_iterations > 0:
        if log:
            log(f"{train_iterations} iterations of real training on {task}")
        out["training"] = time_training(cfg, train_iterations)
    return out
