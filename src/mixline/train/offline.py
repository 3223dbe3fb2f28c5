"""Offline training (CQL on SAC, IQL, or behaviour cloning) from a Minari dataset.

`OfflineConfig` has a `run` and a `cql` section with YAML presets in mixline/configs/offline/ and `--set`
overrides, like `TrainConfig`. `OfflineRunner` loads the dataset's flat view once into tensors,
sets the observation normalizer from the dataset's statistics, draws minibatches from its own
generator, logs fixed metric names to history.jsonl and TensorBoard, and writes atomic checkpoints
with the whole state (networks, optimizers, temperatures, RNGs, history) so `--resume` continues
exactly. SIGINT/SIGTERM finish the update, save and stop.

Under torchrun each rank draws its minibatches from its own shard of the dataset (transitions
rank, rank + K, ...) with its own generator; the networks and temperatures start from rank 0's,
gradients are averaged before clipping, so every rank takes the same steps; rank 0 logs and
checkpoints. The effective batch is K x cql.batch_size.
"""
from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from mixline import distributed
from mixline.algos.cql import CQLConfig, action_slope, make_offline_algo
from mixline.config import ConfigError, apply_overrides, preset_dir, require
from mixline.train import checkpoint
from mixline.train.config import load_preset, merge_sections, parse_sets
from mixline.train.runlog import RunLog, stop_on_signals

OFFLINE_PRESETS = preset_dir("offline")
SECTIONS = ("run", "cql")
FORMAT = "mixline-offline-v2"  # v2: the critics as one batched ensemble
BATCH_KEYS = ("observations", "actions", "rewards", "next_observations", "terminals")


@dataclass(frozen=True)
class OfflineRunConfig:
    updates: int = 20000
    seed: int = 0
    threads: int = 0  # torch threads (0 = all cores)
    log_every: int = 100
    checkpoint_every: int = 1000
    max_minutes: float = 0.0  # wall-clock budget (0 = none)
    # "successful": learn from the episodes that reached the task's success only (BC on them is
    # filtered BC, `--algo filtered_bc`); "all": every episode
    episodes: str = "all"
    # what the critic learned, every diag_every updates on a fixed sample of diag_samples transitions
    # (drawn once from its own seed: learning is the same with or without): `diagnostics` (0 = off)
    diag_every: int = 1000
    diag_samples: int = 2048
    # where the networks learn: cpu, cuda or cuda:N (the dataset is moved there once and batches are
    # gathered there; checkpoints load on any device)
    device: str = "cpu"

    def validate(self) -> None:
        for key in ("updates", "log_every", "checkpoint_every"):
            require(getattr(self, key) >= 1, f"config key 'run.{key}' must be >= 1, got {getattr(self, key)}")
        require(self.max_minutes >= 0, f"config key 'run.max_minutes' must be >= 0, got {self.max_minutes}")
        require(self.diag_every >= 0 and self.diag_samples >= 2,
                f"config keys 'run.diag_every' must be >= 0 and 'run.diag_samples' >= 2, got "
                f"{self.diag_every}, {self.diag_samples}")
        learner_device(self.device, check_available=False)
        require(self.episodes in ("all", "successful"),
                f"config key 'run.episodes' must be all or successful, got {self.episodes!r}")


@dataclass(frozen=True)
class OfflineConfig:
    dataset: str
    run: OfflineRunConfig = field(default_factory=OfflineRunConfig)
    cql: CQLConfig = field(default_factory=CQLConfig)
    preset: str = ""

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        for key in ("hidden", "actor_hidden"):
            d["cql"][key] = list(getattr(self.cql, key))
        return d

    @classmethod
    def from_dict(cls, d: dict) -> OfflineConfig:
        sections = {k: dict(d.get(k, {}) or {}) for k in SECTIONS}
        # a run saved before the key existed learned at a constant rate: it resumes at one
        sections["cql"].setdefault("actor_lr_schedule", "constant")
        return build_offline(d["dataset"], sections, d.get("preset", ""))


def build_offline(dataset: str, sections: dict, preset: str = "") -> OfflineConfig:
    unknown = set(sections) - set(SECTIONS)
    if unknown:
        raise ConfigError(f"unknown config section(s) {sorted(unknown)} (known: {list(SECTIONS)})")
    cql = dict(sections.get("cql", {}) or {})
    for key in ("hidden", "actor_hidden"):
        if key in cql:
            h = cql[key]
            if not isinstance(h, (list, tuple)) or not all(isinstance(x, int) and not isinstance(x, bool) for x in h):
                raise ConfigError(f"config key 'cql.{key}' must be a list of integers, got {h!r}")
            cql[key] = tuple(h)
    return OfflineConfig(dataset=str(dataset),
                         run=apply_overrides(OfflineRunConfig(), sections.get("run", {}) or {}, "run config"),
                         cql=apply_overrides(CQLConfig(), cql, "cql config"), preset=preset)


def make_offline_config(dataset: str, preset: str, sets: list[str] | None = None) -> OfflineConfig:
    over = parse_sets(sets or [], SECTIONS)
    algo = over.get("cql", {}).get("algo") or load_preset(preset, "", OFFLINE_PRESETS).get("cql", {}).get("algo", "cql")
    sections = merge_sections(load_preset(preset, algo, OFFLINE_PRESETS, group="algos"), over)
    return build_offline(dataset, sections, preset)


class OfflineRunner:
    def __init__(self, cfg: OfflineConfig, run_dir, log=None, writer: bool = True):
        from mixline.data.dataset import dataset_meta, load_flat, open_dataset
        self.cfg, self.run_dir, self.log = cfg, Path(run_dir), log or (lambda m: None)
        flat = load_flat(cfg.dataset)
        self.meta = dataset_meta(open_dataset(cfg.dataset))
        if cfg.run.episodes == "successful":
            flat = successful_episodes(flat, cfg.dataset)
        flat = learned_rewards(flat, self.meta, cfg.cql)
        self.device = learner_device(cfg.run.device)
        self.data = {k: torch.as_tensor(flat[k]).to(self.device) for k in BATCH_KEYS}
        pick = np.random.default_rng(cfg.run.seed + 17).choice(len(flat["actions"]),
                                                               min(cfg.run.diag_samples, len(flat["actions"])),
                                                               replace=False)
        self.diag_batch = {"observations": self.data["observations"][pick], "actions": self.data["actions"][pick],
                           "success": torch.as_tensor(flat["success"][pick]).to(self.device)}
        self.size = len(self.data["actions"])
        if self.size < 2:
            raise ConfigError(f"dataset {cfg.dataset} has {self.size} transitions; need at least 2")
        self.obs_dim, self.action_dim = self.data["observations"].shape[1], self.data["actions"].shape[1]
        torch.manual_seed(cfg.run.seed)
        self.algo = make_offline_algo(cfg.cql, self.obs_dim, self.action_dim, self.device)
        self.algo.actor.obs_norm.update(self.data["observations"])  # dataset statistics, fixed from here
        rank, k = distributed.rank(), distributed.world_size()
        distributed.broadcast_tensors(self.algo.parameters())
        if k > 1:  # each rank its own sampled actions
            torch.manual_seed(cfg.run.seed + 7919 * rank)
        self.shard = torch.arange(rank, self.size, k)
        self.generator = torch.Generator().manual_seed(cfg.run.seed + 1 + 7919 * rank)
        self.elapsed_s = 0.0
        self.history: list[dict] = []
        self.runlog = RunLog(self.run_dir, tensorboard=writer)

    @property
    def steps(self) -> int:
        return self.algo.steps

    def state_dict(self) -> dict:
        return {"format": FORMAT, "config": self.cfg.to_dict(), "algo": self.algo.state_dict(),
                "generator": self.generator.get_state(),
                "rng": checkpoint.rng_state(), "elapsed_s": self.elapsed_s, "history": self.history,
                "model_spec": {"obs_dim": self.obs_dim, "action_dim": self.action_dim},
                "dataset_meta": json.dumps(self.meta, default=str)}

    def load_state_dict(self, d: dict) -> None:
        spec = d["model_spec"]
        if (spec["obs_dim"], spec["action_dim"]) != (self.obs_dim, self.action_dim):
            raise ConfigError(f"checkpoint maps {spec['obs_dim']} -> {spec['action_dim']}, the dataset has "
                              f"observations {self.obs_dim} and actions {self.action_dim}")
        self.algo.load_state_dict(d["algo"])
        self.generator.set_state(d["generator"])
        checkpoint.set_rng_state(d["rng"])
        self.elapsed_s, self.history = d["elapsed_s"], list(d["history"])

    def save(self) -> Path | None:
        if not distributed.is_main():  # rank 0 writes; the others hold the same networks
            return None
        return checkpoint.save_raw(self.run_dir / "checkpoints" / "latest.pt", self.state_dict())

    def ranks_in_sync(self) -> bool:
        return distributed.in_sync(self.algo.parameters())

    def batch(self) -> dict[str, torch.Tensor]:
        idx = self.shard[torch.randint(len(self.shard), (self.cfg.cql.batch_size,), generator=self.generator)]
        idx = idx.to(self.device)  # drawn on the CPU generator: the same batches on every device
        return {k: v[idx] for k, v in self.data.items()}

    def done_reason(self) -> str | None:
        r = self.cfg.run
        if self.steps >= r.updates:
            return "updates"
        if r.max_minutes and self.elapsed_s >= 60 * r.max_minutes:
            return "max_minutes"
        return None

    def _schedule_actor_lr(self) -> None:
        """The actor's rate for the coming update, from the update count alone (a resumed run
        continues the same schedule): `bc_lr` during the warm start when set, then constant or cosine."""
        c = self.cfg.cql
        if c.bc_lr and self.steps < c.bc_steps:
            lr = c.bc_lr
        elif c.actor_schedule == "cosine":
            lr = actor_lr_at(c.actor_lr, self.steps, self.cfg.run.updates)
        else:
            lr = c.actor_lr
        for group in self.algo.actor_opt.param_groups:
            group["lr"] = lr

    def _record(self, sums: dict, counts: dict, n: int, dt: float) -> dict:
        """The interval's mean update statistics (each over the updates that returned it: some
        start only after the warm start), plus the critic diagnostics when they are due."""
        rec = {"update": self.steps, "elapsed_s": round(self.elapsed_s, 3),
               **{k: float(v) / counts[k] for k, v in sums.items()}, "perf/updates_per_s": n / dt if dt > 0 else 0.0,
               "lr/actor": self.algo.actor_opt.param_groups[0]["lr"]}
        if self.cfg.run.diag_every and self.steps % self.cfg.run.diag_every == 0:
            rec.update(diagnostics(self.algo, self.diag_batch))
        self.history.append(rec)
        if distributed.is_main():
            self.runlog.append(rec, step=self.steps, purge_step=self.steps, skip="update")
        return rec

    def train(self, progress=None) -> str:
        if distributed.is_main():
            self.runlog.start(self.cfg.to_dict(), self.history)
        torch.set_num_threads(self.cfg.run.threads or torch.get_num_threads())
        sums: dict[str, torch.Tensor] = {}  # summed on the device; read once per log interval
        counts: dict[str, int] = {}
        n, t_log = 0, time.perf_counter()
        reason = distributed.broadcast_object(self.done_reason())
        with stop_on_signals() as stop:
            try:
                while reason is None:
                    t0 = time.perf_counter()
                    self._schedule_actor_lr()
                    stats = self.algo.update(self.batch())
                    self.elapsed_s += time.perf_counter() - t0
                    for k, v in stats.items():
                        sums[k] = sums[k] + v if k in sums else v
                        counts[k] = counts.get(k, 0) + 1
                    n += 1
                    if self.steps % self.cfg.run.log_every == 0:
                        rec = self._record(sums, counts, n, time.perf_counter() - t_log)
                        sums, counts, n, t_log = {}, {}, 0, time.perf_counter()
                        if progress is not None:
                            progress(rec)
                    if self.steps % self.cfg.run.checkpoint_every == 0:
                        self.save()
                    reason = distributed.agreed_stop(stop["signal"] is not None, self.done_reason())
            except KeyboardInterrupt:  # a second SIGINT: the last periodic checkpoint stands
                return "interrupted"
            finally:
                self.runlog.flush()
        self.save()
        return reason

    def close(self) -> None:
        self.runlog.close()


def actor_lr_at(base: float, step: int, total: int) -> float:
    """Cosine decay from `base` at step 0 to 0 at `total`."""
    return 0.5 * base * (1.0 + math.cos(math.pi * min(step, total) / total))


def learner_device(name: str, check_available: bool = True) -> torch.device:
    """`run.device` as a torch device: cpu, cuda or cuda:N (and, with `check_available`, visible)."""
    try:
        dev = torch.device(name)
    except (RuntimeError, TypeError):
        dev = None
    if dev is None or dev.type not in ("cpu", "cuda"):
        raise ConfigError(f"config key 'run.device' must be cpu, cuda or cuda:N, got {name!r}")
    if check_available and dev.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"config key 'run.device' is {name!r}, but no CUDA device is visible to torch")
    return dev


@torch.no_grad()
def diagnostics(algo, b: dict) -> dict[str, float]:
    """What the learner's networks say about the fixed sample `b` (observations, actions, success
    of each transition's episode): the deterministic policy's distance from the data's actions
    (RMS); with a critic, Q (the critics' minimum) of the data's actions, of the policy's and of
    uniform random actions, Q's squared slope in the action at the data's actions (mean |∇ₐQ|²),
    and the ROC AUC with which Q(s, a_data) ranks states of successful episodes above those of
    failed ones (NaN when the sample has only one kind)."""
    obs, act = b["observations"], b["actions"]
    a_pi = algo.actor(obs)
    out = {"diag/action_rms": float(((a_pi - act) ** 2).mean().sqrt())}
    critic = getattr(algo, "critic", None)
    if critic is None:
        return out
    gen = torch.Generator().manual_seed(0)
    rand = (torch.rand(act.shape, generator=gen) * 2 - 1).to(act.device)
    q = {name: critic(obs, a).min(0).values for name, a in (("data", act), ("policy", a_pi), ("random", rand))}
    out.update({f"diag/q_{name}": float(v.mean()) for name, v in q.items()})
    out["diag/policy_above_data"] = float((q["policy"] > q["data"]).float().mean())
    out["diag/success_auc"] = roc_auc(q["data"], b["success"])
    out["diag/action_slope"] = float(action_slope(critic, obs, act))
    return out


def roc_auc(score: torch.Tensor, positive: torch.Tensor) -> float:
    """P(score of a positive > score of a negative), ties counting half (Mann–Whitney U / n₊n₋)."""
    pos, neg = score[positive.bool()], score[~positive.bool()]
    if len(pos) == 0 or len(neg) == 0:
        return float("nan")
    greater = (pos[:, None] > neg[None, :]).float().mean()
    ties = (pos[:, None] == neg[None, :]).float().mean()
    return float(greater + 0.5 * ties)


def successful_episodes(flat: dict, dataset) -> dict:
    """The transitions of the episodes of `flat` that reached success."""
    keep = np.isin(flat["episode"], np.unique(flat["episode"][flat["success"]]))
    if not keep.any():
        raise ConfigError(f"dataset {dataset} has no successful episode (run.episodes=successful keeps nothing)")
    return {k: v[keep] for k, v in flat.items()}


def learned_rewards(flat: dict, meta: dict, cfg: CQLConfig) -> dict:
    """`flat` with the rewards and terminals the critics learn from (`cql.reward`, `cql.success`)."""
    if cfg.reward == "stages":
        return stage_rewards(flat)
    return absorbing_success(flat, meta, cfg.gamma) if cfg.success == "absorbing" else flat


def stage_rewards(flat: dict) -> dict:
    """`flat` with sparse progress rewards: each transition pays the number of stages it completes
    (`stage` is the stage reached after the step; the full task's success step reaches "done"), an
    episode's success step at least 1 (a stage task's stage index stays 0), and the success step is
    terminal."""
    stage = flat["stage"].astype(np.int64)
    starts = np.r_[True, flat["episode"][1:] != flat["episode"][:-1]]
    before = np.where(starts, 0, np.r_[0, stage[:-1]])  # episodes start in stage 0 (coffee/full from home)
    last_won = np.r_[starts[1:], True] & flat["success"]  # the last row of each successful episode
    reward = np.maximum(stage - before, 0)
    reward[last_won] = np.maximum(reward[last_won], 1)
    out = dict(flat)
    out["rewards"] = reward.astype(flat["rewards"].dtype)
    out["terminals"] = flat["terminals"] | last_won
    return out


def absorbing_success(flat: dict, meta: dict, gamma: float) -> dict:
    """`flat` with the last transition of every successful episode made terminal, its reward plus
    the discounted value of the absorbing success state: γ/(1 − γ) × the task's per-step reward
    after success (`Task.success_reward`, from the dataset's task and env config)."""
    from mixline.envs.registry import make_env
    env = make_env(meta["task"], num_envs=1, **{k: v for k, v in meta.get("env_config", {}).items()
                                                 if k not in ("num_threads",)})
    try:
        r_done = float(env.task.success_reward())
    finally:
        env.close()
    last = flat["timeouts"] & flat["success"]
    out = dict(flat)
    out["terminals"] = flat["terminals"] | last
    out["rewards"] = flat["rewards"] + (last * (gamma / (1.0 - gamma) * r_done)).astype(flat["rewards"].dtype)
    return out


def save_offline_policy(path, state: dict) -> Path:
    """The slim checkpoint of an offline run's state (`OfflineRunner.state_dict()`): the actor, its
    config and the dataset's metadata, loadable wherever the full checkpoint is (eval, collect,
    play), a fraction of its size (for shipping under checkpoints/)."""
    slim = {k: state[k] for k in ("format", "config", "model_spec", "dataset_meta", "elapsed_s")}
    slim["algo"] = {"actor": state["algo"]["actor"], "steps": state["algo"]["steps"]}
    return checkpoint.save_raw(path, slim)


def load_offline(path) -> dict:
    """An offline checkpoint (file or run folder), safely loaded."""
    p = Path(path)
    if p.is_dir():
        p = p / "checkpoints" / "latest.pt"
    ckpt = checkpoint.load_raw(p)
    fmt = ckpt.get("format")
    if fmt != FORMAT:
        older = isinstance(fmt, str) and fmt.startswith("mixline-offline-")
        raise ConfigError(f"{p} is a mixline offline checkpoint of format {fmt}; this version reads {FORMAT} "
                          "(train it again)" if older else f"{p} is not a mixline offline checkpoint (format {FORMAT})")
    return ckpt


def load_offline_policy(path):
    """(deterministic actor with its normalizer, config, checkpoint) of an offline run."""
    from mixline.algos.cql import TanhGaussianActor
    ckpt = load_offline(path)
    cfg = OfflineConfig.from_dict(ckpt["config"])
    spec = ckpt["model_spec"]
    actor = TanhGaussianActor(spec["obs_dim"], spec["action_dim"], cfg.cql.actor_layers, cfg.cql.activation)
    actor.load_state_dict(ckpt["algo"]["actor"])
    return actor.eval(), cfg, ckpt
