"""Training configuration: `run`, `ppo`, `wait`, `env` and `warm_start` sections, YAML presets, `--set` overrides.

Presets live in mixline/configs/train/<preset>.yaml: a `defaults` block and optional per-task blocks under
`tasks:` that override it. Every key is overridable from the command line as `section.key=value`
(values parsed as YAML, so `ppo.hidden=[128,64]` works); `wait=off` is short for `wait.mode=off`.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from mixline.algos.ppo import DEMONSTRATIONS, PPOConfig
from mixline.algos.wait import WaitConfig, WaitPhase
from mixline.config import ConfigError, apply_overrides, preset_dir, require

PRESET_DIR = preset_dir("train")
SECTIONS = ("run", "ppo", "wait", "env", "warm_start")


@dataclass(frozen=True)
class RunConfig:
    num_envs: int = 64
    max_iterations: int = 1000
    max_minutes: float = 0.0  # wall-clock budget (0 = none); the run checkpoints and stops there
    seed: int = 0
    learn_threads: int = 0  # torch threads for the update (0 = all cores); rollouts use 1
    checkpoint_every: int = 25  # iterations
    stop_success: float = 0.0  # stop once the rolling task success reaches this (final wait phase; 0 = off;
    #                            ignored when a held-out evaluation runs: then that decides)
    success_window: int = 200  # finished episodes in the rolling success rate
    # held-out evaluation (mixline.train.heldout): selects the policy and stops the run
    eval_every: int = 0  # iterations between evaluations (0 = none)
    eval_episodes: int = 64
    eval_seed: int | None = None  # default: seed + 100003, never a training seed
    eval_bank: str = ""  # insert/stir: held-out start states (a bank training does not use)
    eval_target: float = 0.0  # stop once the held-out success reaches this ...
    eval_consecutive: int = 2  # ... this many evaluations in a row (0 target: never)
    # each evaluation also writes the evaluated policy as checkpoints/heldout/iter_<N>.pt (slim,
    # ~0.7 MB; its success is eval/success at iteration N of history.jsonl): the training history
    # that datasets of mixed quality are collected from (`mixline collect --policy STAGE=A,B`)
    keep_heldout_policies: bool = True
    # "cpu" (MuJoCo C on threads), "cuda[:K]" (MuJoCo Warp; under torchrun "cuda" = each rank's
    # local GPU) or "warp-cpu" (MuJoCo Warp on its CPU device, for checks)
    device: str = "cpu"

    def validate(self) -> None:
        require(self.num_envs >= 1, f"config key 'run.num_envs' must be >= 1, got {self.num_envs}")
        require(self.max_iterations >= 1, f"config key 'run.max_iterations' must be >= 1, got {self.max_iterations}")
        require(self.max_minutes >= 0, f"config key 'run.max_minutes' must be >= 0, got {self.max_minutes}")
        require(self.checkpoint_every >= 1,
                f"config key 'run.checkpoint_every' must be >= 1, got {self.checkpoint_every}")
        require(self.success_window >= 1, f"config key 'run.success_window' must be >= 1, got {self.success_window}")
        require(self.eval_every >= 0, f"config key 'run.eval_every' must be >= 0, got {self.eval_every}")
        require(self.eval_episodes >= 1, f"config key 'run.eval_episodes' must be >= 1, got {self.eval_episodes}")
        require(0 <= self.eval_target <= 1, f"config key 'run.eval_target' must be in [0, 1], got {self.eval_target}")
        require(self.eval_consecutive >= 1,
                f"config key 'run.eval_consecutive' must be >= 1, got {self.eval_consecutive}")
        require(self.eval_seed is None or self.eval_seed != self.seed,
                f"config key 'run.eval_seed' must differ from the training seed {self.seed}")


@dataclass(frozen=True)
class WarmStartConfig:
    episodes: int = 0  # expert episodes to clone (0 = no warm start: PPO from a random policy)
    noise: float = 0.3  # std of the Gaussian noise on the actions the expert sends (labels are clean)
    epochs: int = 40
    batch: int = 512
    lr: float = 1e-3
    num_envs: int = 64
    critic_iterations: int = 0  # first PPO iterations after the warm start that train the critic only
    successes_only: bool = False  # clone only the demonstrations that ended in success

    def validate(self) -> None:
        for key in ("episodes", "critic_iterations"):
            require(getattr(self, key) >= 0, f"config key 'warm_start.{key}' must be >= 0, got {getattr(self, key)}")
        for key in ("epochs", "batch", "num_envs"):
            require(getattr(self, key) >= 1, f"config key 'warm_start.{key}' must be >= 1, got {getattr(self, key)}")
        require(self.noise >= 0, f"config key 'warm_start.noise' must be >= 0, got {self.noise}")
        require(self.lr > 0, f"config key 'warm_start.lr' must be > 0, got {self.lr}")


@dataclass(frozen=True)
class TrainConfig:
    task: str
    run: RunConfig = field(default_factory=RunConfig)
    ppo: PPOConfig = field(default_factory=PPOConfig)
    wait: WaitConfig = field(default_factory=WaitConfig)
    env: dict = field(default_factory=dict)  # env overrides (validated when the env is built)
    warm_start: WarmStartConfig = field(default_factory=WarmStartConfig)
    preset: str = ""

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["ppo"]["hidden"] = list(self.ppo.hidden)
        d["wait"]["phases"] = [dataclasses.asdict(p) | {"learn": list(p.learn)} for p in self.wait.phases]
        return d

    @classmethod
    def from_dict(cls, d: dict) -> TrainConfig:
        return build(d["task"], {k: d.get(k, {}) for k in SECTIONS}, preset=d.get("preset", ""))


def _section(name: str, cfg, values: dict):
    if not isinstance(values, dict):
        raise ConfigError(f"config section '{name}' must be a mapping, got {values!r}")
    values = dict(values)
    if name == "ppo" and "hidden" in values:
        h = values["hidden"]
        if not isinstance(h, (list, tuple)) or not all(isinstance(x, int) and not isinstance(x, bool) for x in h):
            raise ConfigError(f"config key 'ppo.hidden' must be a list of integers, got {h!r}")
        values["hidden"] = tuple(h)
    if name == "wait" and "phases" in values:
        ph = values["phases"] or []
        if not isinstance(ph, (list, tuple)) or not all(isinstance(p, (dict, WaitPhase)) for p in ph):
            raise ConfigError(f"config key 'wait.phases' must be a list of mappings, got {ph!r}")
        values["phases"] = tuple(p if isinstance(p, WaitPhase) else WaitPhase.from_dict(p) for p in ph)
    return apply_overrides(cfg, values, where=f"{name} config")


def build(task: str, sections: dict, preset: str = "") -> TrainConfig:
    unknown = set(sections) - set(SECTIONS)
    if unknown:
        raise ConfigError(f"unknown config section(s) {sorted(unknown)} (known: {list(SECTIONS)})")
    env = sections.get("env", {}) or {}
    if not isinstance(env, dict):
        raise ConfigError(f"config section 'env' must be a mapping, got {env!r}")
    cfg = TrainConfig(task=task, run=_section("run", RunConfig(), sections.get("run", {}) or {}),
                      ppo=_section("ppo", PPOConfig(), sections.get("ppo", {}) or {}),
                      wait=_section("wait", WaitConfig(), sections.get("wait", {}) or {}),
                      env=dict(env), preset=preset,
                      warm_start=_section("warm_start", WarmStartConfig(), sections.get("warm_start", {}) or {}))
    plays = [p.name for p in cfg.wait.phase_list if p.locked == "play"] if cfg.wait.mode == "on" else []
    if plays and not cfg.ppo.actor_per_arm:
        raise ConfigError(f"wait phase(s) {plays} let a locked arm play its policy: that needs one actor per arm "
                          "(ppo.actor_per_arm=true, ppo.shared=false), or a shared actor would change it")
    if cfg.ppo.cql and cfg.ppo.cql_dataset == DEMONSTRATIONS and not cfg.warm_start.episodes:
        raise ConfigError("config key 'ppo.cql_dataset: demonstrations' (D = the warm start's expert states) "
                          "needs a warm start (warm_start.episodes > 0)")
    return cfg


def merge_sections(base: dict, over: dict) -> dict:
    out = {k: dict(v) if isinstance(v, dict) else v for k, v in base.items()}
    for sec, values in over.items():
        if isinstance(values, dict) and isinstance(out.get(sec), dict):
            out[sec] = {**out[sec], **values}
        else:
            out[sec] = values
    return out


def parse_sets(items: list[str], sections: tuple[str, ...] = SECTIONS) -> dict:
    """['ppo.lr=1e-4', 'wait=off'] -> {'ppo': {'lr': 1e-4}, 'wait': {'mode': 'off'}}."""
    out: dict = {}
    for item in items or []:
        if "=" not in item:
            raise ConfigError(f"--set expects section.key=value, got '{item}'")
        key, raw = item.split("=", 1)
        value = yaml.safe_load(raw) if raw.strip() else ""
        if key == "wait":
            key = "wait.mode"
        if isinstance(value, bool) and key == "wait.mode":  # YAML reads on/off as booleans
            value = "on" if value else "off"
        if "." not in key:
            raise ConfigError(f"--set key '{key}' must be section.key with section one of {list(sections)}")
        sec, name = key.split(".", 1)
        if sec not in sections:
            raise ConfigError(f"--set key '{key}': unknown section '{sec}' (known: {list(sections)})")
        out.setdefault(sec, {})[name] = value
    return out


def check_resume_sets(stored: dict, sets: dict, allowed: set[str]) -> None:
    """Refuse --resume overrides outside `allowed` that differ from the stored run's config; repeating
    the run's own command with --resume (the same values) is accepted."""
    changed = {f"{s}.{k}" for s, kv in sets.items() for k, v in kv.items() if stored.get(s, {}).get(k) != v}
    if changed - allowed:
        raise ConfigError(f"--resume can only change {sorted(allowed)}, not {sorted(changed - allowed)}")


def load_preset(preset: str, task: str, directory: Path = PRESET_DIR, group: str = "tasks") -> dict:
    """A preset's `defaults` with its `group` entry for `task` over them (training presets: per
    task; offline presets: `algos`, per algorithm)."""
    path = Path(preset) if preset.endswith((".yaml", ".yml")) else directory / f"{preset}.yaml"
    if not path.is_file():
        known = sorted(p.stem for p in directory.glob("*.yaml"))
        raise ConfigError(f"unknown preset '{preset}' (no file {path}; known presets: {known})")
    data = yaml.safe_load(path.read_text()) or {}
    if not isinstance(data, dict):
        raise ConfigError(f"preset file {path} must hold a mapping")
    entries = data.get(group, {}) or {}
    return merge_sections(data.get("defaults", {}) or {}, entries.get(task, {}) or {})


def make_config(task: str, preset: str, sets: list[str] | None = None) -> TrainConfig:
    sections = merge_sections(load_preset(preset, task), parse_sets(sets or []))
    return build(task, sections, preset=preset)
