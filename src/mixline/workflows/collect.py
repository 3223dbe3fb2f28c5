"""Collect whole-task episodes on coffee/full as a Minari dataset:
`collect_dataset(CollectSpec(...)) -> CollectResult`.

Sources: the scripted expert; the stage policies chained (stage k+1's policy takes over at stage k's
success, or `switch_delay` steps later); or mixed (the first share of the envs driven by the expert,
the rest by the policies). A stage may have several policy versions (checkpoints of one training's
history, robomimic's "machine-generated" data): each env acts with one of them. With policies, the
env config is the grasp_lift policy's training config (plus overrides). Success ends an episode as
a truncation: the dataset's episodes stop where the task is done, and the success step is a time-out
(bootstrapped), not a terminal.
"""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from pathlib import Path

from mixline.config import ConfigError
from mixline.train.provenance import current
from mixline.workflows._log import progress_bar
from mixline.workflows.evaluate import check_episode_spec

STAGES = ("grasp_lift", "insert", "stir")
# Stage-task keys of a policy's training env config that do not carry over to the full task.
STAGE_ONLY_KEYS = ("stage", "episode_length", "state_bank", "state_bank_fraction", "truncate_on_success",
                   "terminate_on_success", "num_threads")


@dataclass(frozen=True)
class CollectSpec:
    source: str = "expert"  # expert | policies | mixed
    policies: dict = field(default_factory=dict)  # stage -> checkpoint file or run folder, or a list of them
    noise_scale: float = 0.0  # act with each policy's trained Gaussian noise times this (0: the means)
    switch_delay: int = 0
    expert_fraction: float = 0.5  # mixed: share of envs driven by the expert
    episodes: int = 256
    num_envs: int = 64
    seed: int = 0
    env: dict = field(default_factory=dict)  # env config overrides
    out: str | None = None  # default runs/datasets/<dataset_id>
    dataset_id: str | None = None  # default mixline/coffee-full/<source>-v0
    overwrite: bool = False
    threads: int = 0
    command: str = ""  # the command line, recorded in the dataset's metadata
    quiet: bool = False


@dataclass(frozen=True)
class CollectResult:
    dataset: str
    dataset_id: str
    episodes: int
    transitions: int
    success_rate: float
    stage_reached_counts: dict
    mean_length: float
    source: str
    seed: int
    noise_scale: float
    total_wall_clock_s: float
    extra: dict = field(default_factory=dict)  # the rest of the collection summary
    command: str = ""
    provenance: dict = field(default_factory=dict)  # code, libraries and machine (train.provenance.current)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        return {**d.pop("extra"), **d}


def versions(paths) -> list[str]:
    """A stage's policy versions: one path or a list of them."""
    return [paths] if isinstance(paths, (str, Path)) else list(paths)


def check_collect_spec(spec: CollectSpec) -> None:
    check_episode_spec(spec.episodes, spec.num_envs, None)
    if spec.source not in ("expert", "policies", "mixed"):
        raise ConfigError(f"--source must be expert, policies or mixed, got {spec.source!r}")
    if spec.switch_delay < 0:
        raise ConfigError(f"--switch-delay must be >= 0, got {spec.switch_delay}")
    if spec.noise_scale < 0:
        raise ConfigError(f"--noise-scale must be >= 0, got {spec.noise_scale}")
    if spec.noise_scale > 0 and spec.source == "expert":
        raise ConfigError("--noise-scale is for --source policies or mixed")
    if not 0.0 <= spec.expert_fraction <= 1.0:
        raise ConfigError(f"--expert-fraction must be in [0, 1], got {spec.expert_fraction}")
    needed = spec.source != "expert"
    if set(spec.policies) - set(STAGES):
        raise ConfigError(f"--policy takes STAGE=CHECKPOINT with STAGE one of {STAGES}, got "
                          f"{sorted(set(spec.policies) - set(STAGES))}")
    if needed and set(spec.policies) != set(STAGES):
        raise ConfigError(f"--source policies/mixed needs --policy for every stage {STAGES}; missing "
                          f"{sorted(set(STAGES) - set(spec.policies))}")
    if not needed and spec.policies:
        raise ConfigError("--policy is for --source policies or mixed")
    if any(not versions(v) for v in spec.policies.values()):
        raise ConfigError("--policy needs at least one checkpoint per stage")


def collect_dataset(spec: CollectSpec) -> CollectResult:
    check_collect_spec(spec)
    import torch

    from mixline.control.expert import CoffeeExpert
    from mixline.data.collect import ExpertSource, Mixed, StageChain, VersionMix, collect
    from mixline.data.dataset import write_dataset
    from mixline.envs.registry import make_env
    from mixline.train.actor import LoadedPolicy

    t_start = time.perf_counter()
    torch.set_num_threads(1)
    loaded = {stage: [LoadedPolicy(p) for p in versions(paths)] for stage, paths in spec.policies.items()}
    env_kw = {"truncate_on_success": True}
    if loaded:
        env_kw.update({k: v for k, v in loaded["grasp_lift"][0].env.items() if k not in STAGE_ONLY_KEYS})
    env_kw.update(spec.env)
    env = make_env("coffee/full", num_envs=spec.num_envs, seed=spec.seed, num_threads=spec.threads, **env_kw)
    try:
        gen = torch.Generator(device=env.device).manual_seed(spec.seed + 104729)
        actors = [VersionMix(env, [lp.actor(env, noise_scale=spec.noise_scale, generator=gen) for lp in loaded[stage]],
                             spec.seed + 31 * k) for k, stage in enumerate(STAGES)] if loaded else []
        if spec.source == "expert":
            actor = ExpertSource(CoffeeExpert(env))
        elif spec.source == "policies":
            actor = StageChain(env, actors, spec.switch_delay)
        else:
            actor = Mixed(env, CoffeeExpert(env), StageChain(env, actors, spec.switch_delay),
                          round(spec.expert_fraction * spec.num_envs))
        bar = progress_bar(spec.quiet, spec.episodes, unit="ep", desc=f"collect {spec.source}")
        episodes, summary = collect(env, actor, spec.episodes, spec.seed,
                                    progress=(lambda k: bar.update(k - bar.n)) if bar else None)
        if bar is not None:
            bar.close()
        sources = ["expert"] if spec.source == "expert" else (
            [f"policy:{s}" for s in STAGES] + (["expert"] if spec.source == "mixed" else []))
        dataset_id = spec.dataset_id or f"mixline/coffee-full/{spec.source}-v0"
        out = Path(spec.out) if spec.out else Path("runs/datasets") / dataset_id
        env_config = {**env_kw, "episode_length": env.episode_length}
        meta = {"command": spec.command, "source": spec.source, "seed": spec.seed, "num_envs": spec.num_envs,
                "policies": {s: versions(v) for s, v in spec.policies.items()},
                "policy_versions": {s: a.assignment_counts() for s, a in zip(STAGES, actors)},
                "noise_scale": spec.noise_scale, "switch_delay": spec.switch_delay,
                "expert_fraction": spec.expert_fraction if spec.source == "mixed" else None, "summary": summary,
                "source_ids": {"expert": 0, "grasp_lift": 1, "insert": 2, "stir": 3}}
        write_dataset(out, dataset_id, episodes, "coffee/full", env_config, env.obs_dim, env.action_dim, sources,
                      meta, overwrite=spec.overwrite)
    finally:
        env.close()
    main = {k: summary.pop(k) for k in ("episodes", "transitions", "success_rate", "stage_reached_counts",
                                        "mean_length")}
    return CollectResult(dataset=str(out), dataset_id=dataset_id, **main, source=spec.source, seed=spec.seed,
                         noise_scale=spec.noise_scale, total_wall_clock_s=round(time.perf_counter() - t_start, 2),
                         extra=summary, command=spec.command, provenance=current())
