"""Our offline learners against d3rlpy's (issue 26, item 6): d3rlpy 2.8's CQL and IQL at their
documented defaults, with our network sizes, trained on one of our datasets and evaluated through
our env exactly as `mixline compare` evaluates ours (coffee/full, 256 episodes, 64 envs, one seed);
and the update rates of both libraries, timed side by side in this run on the same data.

d3rlpy pins gymnasium 1.0.0, so it lives in its own environment (`make d3rlpy` builds .venv-d3rlpy
with mixline and the optional extra `d3rlpy`):

    .venv-d3rlpy/bin/python benchmarks/d3rlpy_crosscheck.py --dataset runs/recipe-seed2-grip/dataset \
        --json docs/results/offline-d3rlpy.json

Our success on the same data comes from `mixline compare` (docs/results/offline-compare-chained.json);
this script trains d3rlpy's learners only (one seed each; --algos, --updates) and times ours in
--timing-rounds windows of --timing-updates updates, interleaved with theirs. Defaults kept: no
observation or reward scaling (ours normalizes observations and scales rewards by
cql.reward_scale), d3rlpy's learning rates, batch 256, CQL's conservative weight 5 with its
Lagrange threshold 10, IQL's expectile 0.7, β 3, clip 100.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from functools import partial
from pathlib import Path

import numpy as np
import torch

from mixline.algos.cql import make_offline_algo
from mixline.bench.env_throughput import machine_info
from mixline.data.atomic import atomic_write_text
from mixline.data.dataset import dataset_meta, load_flat, open_dataset
from mixline.train import provenance
from mixline.train.offline import make_offline_config


def d3rlpy_config(algo: str, hidden: list[int], observation_scaler: str = "none"):
    """d3rlpy's config of `algo` at its defaults, every network with our hidden sizes (and d3rlpy's
    ReLU: it has no ELU, our activation); `observation_scaler` "standard": d3rlpy's standardisation
    of the observations by the dataset's mean and std (ours always normalises; d3rlpy's default
    does not)."""
    import d3rlpy
    enc = d3rlpy.models.VectorEncoderFactory(hidden_units=list(hidden))
    scale = ({"observation_scaler": d3rlpy.preprocessing.StandardObservationScaler()}
             if observation_scaler == "standard" else {})
    if algo == "cql":
        return d3rlpy.algos.CQLConfig(actor_encoder_factory=enc, critic_encoder_factory=enc, **scale)
    if algo == "iql":
        return d3rlpy.algos.IQLConfig(actor_encoder_factory=enc, critic_encoder_factory=enc,
                                      value_encoder_factory=enc, **scale)
    if algo == "bc":  # a check of this script's evaluation path: d3rlpy's deterministic BC
        return d3rlpy.algos.BCConfig(encoder_factory=enc, **scale)
    raise SystemExit(f"d3rlpy_crosscheck: unknown algorithm {algo!r} (cql, iql, bc)")


def mdp_dataset(flat: dict):
    import d3rlpy
    return d3rlpy.dataset.MDPDataset(observations=flat["observations"], actions=flat["actions"],
                                     rewards=flat["rewards"], terminals=flat["terminals"].astype(np.float32),
                                     timeouts=flat["timeouts"].astype(np.float32))


def d3rlpy_rate(learner, data, steps: int) -> float:
    return steps / fit_quietly(learner, data, steps)


def fit_quietly(learner, data, steps: int) -> float:
    """`steps` updates of d3rlpy's own training loop (its sampling included); wall seconds."""
    import d3rlpy
    t0 = time.perf_counter()
    learner.fit(data, n_steps=steps, n_steps_per_epoch=steps, show_progress=False, save_interval=10**9,
                logger_adapter=d3rlpy.logging.NoopAdapterFactory())
    return time.perf_counter() - t0


class OurUpdates:
    """Our learner (cpu preset, with `sets`) on the same transitions, batches drawn as the runner does;
    built and warmed up once (torch.compile's first calls), then timed window by window."""

    def __init__(self, algo: str, flat: dict, dataset: str, seed: int, sets: list[str]):
        self.cfg = make_offline_config(dataset, "cpu", [*sets, f"cql.algo={algo}"]).cql
        torch.manual_seed(seed)
        self.data = {k: torch.as_tensor(flat[k]) for k in ("observations", "actions", "rewards",
                                                           "next_observations", "terminals")}
        self.learner = make_offline_algo(self.cfg, self.data["observations"].shape[1],
                                         self.data["actions"].shape[1])
        self.learner.actor.obs_norm.update(self.data["observations"])
        self.generator = torch.Generator().manual_seed(seed + 1)
        self.rate(20)  # warm-up (first-call allocations, compilation)

    def rate(self, steps: int) -> float:
        """Updates/s over `steps` updates (the last update's statistics read, so none is pending)."""
        n, t0 = len(self.data["actions"]), time.perf_counter()
        for _ in range(steps):
            idx = torch.randint(n, (self.cfg.batch_size,), generator=self.generator)
            stats = self.learner.update({k: v[idx] for k, v in self.data.items()})
        float(stats[next(iter(stats))])
        return steps / (time.perf_counter() - t0)


def interleaved_rates(theirs, ours, rounds: int) -> dict:
    """Both libraries' rates in alternating windows, theirs first and last (d, o, d, o, ..., d): each
    of our windows is compared with the mean of the two of theirs around it, and the ratio reported
    is the median of those `rounds` ratios (the VM's speed drifts between windows)."""
    d3, mine = [theirs()], []
    for _ in range(rounds):
        mine.append(ours())
        d3.append(theirs())
    ratios = [m / ((d3[i] + d3[i + 1]) / 2) for i, m in enumerate(mine)]
    return {"d3rlpy_updates_per_s": [round(r, 2) for r in d3],
            "ours_updates_per_s_windows": [round(r, 2) for r in mine],
            "ours_updates_per_s": round(float(np.median(mine)), 2), "ratio_windows": [round(r, 3) for r in ratios],
            "ours_over_d3rlpy": round(float(np.median(ratios)), 2)}


class D3rlpyActor:
    """A d3rlpy learner's greedy action on the env's last observation (`run_episodes`' interface)."""

    def __init__(self, env, learner):
        self.env, self.learner = env, learner

    def act(self) -> torch.Tensor:
        obs = self.env.last_obs.cpu().numpy().astype(np.float32)
        return torch.as_tensor(self.learner.predict(obs), dtype=torch.float32).clamp(-1.0, 1.0)


def evaluate(learner, meta: dict, episodes: int, seed: int) -> dict:
    """Whole-task episodes as `mixline eval` runs an offline policy of this dataset."""
    from types import SimpleNamespace

    from mixline.envs.registry import make_env
    from mixline.evaluation import run_episodes, summarize
    from mixline.workflows.evaluate import eval_env_config
    task = meta.get("task", "coffee/full")  # as LoadedPolicy reads an offline checkpoint's dataset metadata
    loaded = SimpleNamespace(task=task, env=dict(meta.get("env_config", {})), path=".", cfg=None)
    env_kw = eval_env_config(loaded, task, {}, None)
    env = make_env(task, num_envs=min(64, episodes), seed=seed, **env_kw)
    try:
        summary = summarize(run_episodes(env, D3rlpyActor(env, learner), episodes), task.split("/")[-1])
    finally:
        env.close()
    return {k: summary[k] for k in ("successes", "episodes", "success_rate", "success_ci95", "stage_success",
                                    "failures", "mean_return")}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--dataset", required=True, help="a dataset folder written by mixline collect")
    p.add_argument("--algos", default="iql,cql", help="of cql, iql and bc (d3rlpy's BC: a check of the evaluation)")
    p.add_argument("--updates", type=int, default=24000, help="d3rlpy's updates per learner (our cpu preset's)")
    p.add_argument("--timing-updates", type=int, default=300, help="updates per timing window")
    p.add_argument("--timing-rounds", type=int, default=3,
                   help="our timing windows, each between two of d3rlpy's (the ratio: their median)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--episodes", type=int, default=256)
    p.add_argument("--eval-seed", type=int, default=7001)
    p.add_argument("--threads", type=int, default=2, help="torch threads for both libraries")
    p.add_argument("--ours-set", dest="ours_sets", action="append", default=[], metavar="cql.KEY=VALUE",
                   help="our learner's overrides for its timing (e.g. cql.compile=true: the same learning "
                        "within float32 rounding, tests/test_offline.py)")
    p.add_argument("--observation-scaler", choices=("none", "standard"), default="none",
                   help="d3rlpy's observation scaler (none: its default)")
    p.add_argument("--timing-only", action="store_true",
                   help="time the update rates only (no training past the timing windows, no evaluation)")
    p.add_argument("--json", default=None, help="write the result here (atomically)")
    args = p.parse_args(argv)
    try:
        import d3rlpy
    except ImportError:
        print("d3rlpy_crosscheck: d3rlpy is not installed here (make d3rlpy; run with .venv-d3rlpy/bin/python)",
              file=sys.stderr)
        return 2
    if not Path(args.dataset).is_dir():
        print(f"d3rlpy_crosscheck: {args.dataset} is not a dataset folder", file=sys.stderr)
        return 2
    torch.set_num_threads(args.threads)
    flat = load_flat(args.dataset)
    meta = dataset_meta(open_dataset(args.dataset))
    data = mdp_dataset(flat)
    ours = make_offline_config(args.dataset, "cpu").cql
    out = {"command": " ".join(["python", *sys.argv]), "dataset": args.dataset, "transitions": len(flat["actions"]),
           "d3rlpy": d3rlpy.__version__, "updates": args.updates, "seed": args.seed, "episodes": args.episodes,
           "eval_seed": args.eval_seed, "threads": args.threads, "hidden": list(ours.hidden),
           "ours_sets": args.ours_sets, "observation_scaler": args.observation_scaler,
           "activation": {"ours": ours.activation, "d3rlpy": "relu"}, "machine": machine_info(),
           "provenance": provenance.current(), "results": {}}
    for algo in args.algos.split(","):
        d3rlpy.seed(args.seed)
        cfg = d3rlpy_config(algo, ours.hidden, args.observation_scaler)
        learner = cfg.create(device="cpu:0")
        learner.build_with_dataset(data)
        # the rates, side by side in alternating windows (the VM's speed drifts)
        ours_rate = partial(OurUpdates(algo, flat, args.dataset, args.seed, args.ours_sets).rate, args.timing_updates)
        rates = interleaved_rates(partial(d3rlpy_rate, learner, data, args.timing_updates), ours_rate,
                                  args.timing_rounds)
        del ours_rate  # its learner and data copy
        rest = 0 if args.timing_only else args.updates - (args.timing_rounds + 1) * args.timing_updates
        print(f"{algo}: d3rlpy {rates['d3rlpy_updates_per_s']} updates/s, ours {rates['ours_updates_per_s_windows']}, "
              f"ratio {rates['ours_over_d3rlpy']}; training {rest} more", file=sys.stderr)
        train_s = fit_quietly(learner, data, rest) if rest > 0 else 0.0
        result = None if args.timing_only else evaluate(learner, meta, args.episodes, args.eval_seed)
        if result is not None:
            print(f"{algo}: d3rlpy {result['successes']}/{result['episodes']}", file=sys.stderr)
        out["results"][algo] = {
            "config": json.loads(cfg.serialize()),  # d3rlpy's own record of the config it ran
            **rates, "train_s": round(train_s, 1),
            "evaluation": result}
        if args.json:  # after every algorithm: a crash keeps what was measured
            atomic_write_text(args.json, json.dumps(out, indent=2) + "\n")
    print(json.dumps(out["results"], indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
