"""Env throughput against the raw MuJoCo bound on the same worlds, and its thread scaling.

For each thread count T (1, the powers of two below `threads`, and `threads`) two things are timed:

* env: `BatchedEnv.step` with random actions in [-1, 1] (a bank generated up front and cycled), on
  an env made with `num_threads=T`; reported as env steps/s (batch steps x num_envs per second).
* raw: plain `mujoco.mj_step(m, d, substeps)` on N `MjData` copies of that env's current worlds
  (`get_physics_state` + `mj_setState`, replaying the controls the env's action rule sends for the
  same action bank), scheduled over T threads by the
  backend's own `WorldPool`, and nothing else. Reported as physics
  steps/s (`mj_step` substeps) and, divided by substeps, as raw env-equivalent steps/s.

The measurements are interleaved, because a shared machine is noisy: in each repeat every
(env|raw, T) configuration gets `seconds` of timed stepping, taken round-robin in slices of
`slice_seconds` (the order alternates per round and per repeat), and the medians over repeats are
reported. Each sample also records how many CPUs other processes used meanwhile (from /proc/stat),
so a noisy figure can be recognised. ratio = env / raw at each T; speedup = value at T / value at
1 thread.
"""
from __future__ import annotations

import gc
import os
import platform
import statistics
import time
from dataclasses import dataclass

import mujoco
import numpy as np
import torch

from mixline.config import ConfigError
from mixline.sim.cpu import FULL_PHYSICS, WorldPool
from mixline.train.provenance import cpu_model

# Bars of issue 27: at 64 envs and 2 threads, env >= 0.85 x raw, and the env keeps >= 0.95 of raw
# MuJoCo's own 1 -> 2 thread speedup (same run)
RATIO_BAR = 0.85
SPEEDUP_BAR = 0.95
BAR_NUM_ENVS = 64
BAR_THREADS = 2


@dataclass(frozen=True)
class BenchConfig:
    task: str = "coffee/grasp_lift"
    num_envs: int = 64
    threads: int = 2
    seconds: float = 5.0
    repeats: int = 3
    warmup_steps: int = 5  # batch steps before each timed measurement
    slice_seconds: float = 0.25  # measurements are taken round-robin in slices of this length
    seed: int = 0
    env: tuple = ()  # (key, value) env overrides of the measured env

    def validate(self) -> None:
        from mixline.envs.registry import make_env

        _require_int(self.num_envs, "num-envs", 1)
        _require_int(self.threads, "threads", 1)
        _require_int(self.repeats, "repeats", 1)
        _require_int(self.warmup_steps, "warmup", 0)
        for flag, value in (("seconds", self.seconds), ("slice", self.slice_seconds)):
            if not (isinstance(value, (int, float)) and not isinstance(value, bool) and value > 0
                    and np.isfinite(value)):
                raise ConfigError(f"--{flag} must be a positive number, got {value!r}")
        if self.threads > self.num_envs:
            raise ConfigError(f"--threads ({self.threads}) must not exceed --num-envs ({self.num_envs}): "
                              "the backend never uses more threads than worlds")
        # an unknown task (with the closest known name) or a bad env key fails here, named
        make_env(self.task, 1, **dict(self.env)).close()


def _require_int(value, flag: str, low: int) -> None:
    if not isinstance(value, int) or isinstance(value, bool) or value < low:
        raise ConfigError(f"--{flag} must be an integer >= {low}, got {value!r}")


def thread_counts(threads: int) -> list[int]:
    """1, the powers of two below `threads`, and `threads`."""
    counts = {1, threads}
    p = 2
    while p < threads:
        counts.add(p)
        p *= 2
    return sorted(counts)


class RawStepper:
    """N `MjData` stepped by plain `mj_step(m, d, substeps)` on the same `WorldPool` as `CpuBackend`."""

    def __init__(self, model: mujoco.MjModel, num_envs: int, substeps: int, num_threads: int):
        self.model = model
        self.substeps = substeps
        self.datas = [mujoco.MjData(model) for _ in range(num_envs)]
        self._pool = WorldPool(num_envs, num_threads)  # the backend's scheduling, nothing else

    def load(self, states: np.ndarray, controls: np.ndarray) -> None:
        """Copy full physics states (mjSTATE_FULLPHYSICS rows) into the worlds; `controls` (K, N, nu)
        is the control sequence replayed by `step(k)` (cycled), as the env would have sent it."""
        m = self.model
        for d, s in zip(self.datas, states):
            mujoco.mj_resetData(m, d)
            mujoco.mj_setState(m, d, s, FULL_PHYSICS)
            mujoco.mj_forward(m, d)
        self.controls = controls
        self._k = 0

    def _step_block(self, ids) -> None:
        m, n, datas, ctrl = self.model, self.substeps, self.datas, self.controls[self._k % len(self.controls)]
        for i in ids:
            d = datas[i]
            d.ctrl[:] = ctrl[i]
            mujoco.mj_step(m, d, n)

    def step(self, k: int) -> None:
        self._k = k
        self._pool.run(self._step_block)

    def close(self) -> None:
        self._pool.close()


def _control_sequence(env, bank) -> np.ndarray:
    """The controls (K, N, nu) the env's task sends for the actions in `bank`, from its current
    targets; the task's state is restored afterwards."""
    task, ctrl = env.task, env.backend.ctrl
    saved_targets, saved_ctrl = task.targets.clone(), ctrl.clone()
    out = []
    for a in bank:
        task.apply_actions(a)
        out.append(ctrl.numpy().copy())
    task.targets, ctrl[:] = saved_targets, saved_ctrl
    return np.stack(out)


def _system_busy_s() -> float | None:
    """CPU-seconds all CPUs spent busy since boot (Linux /proc/stat), or None."""
    try:
        with open("/proc/stat") as f:
            fields = [int(x) for x in f.readline().split()[1:]]
    except (OSError, ValueError):
        return None
    idle = fields[3] + (fields[4] if len(fields) > 4 else 0)
    return (sum(fields[:8]) - idle) / os.sysconf("SC_CLK_TCK")


def _timed(step, seconds: float, warmup_steps: int) -> tuple[int, float, float | None]:
    """Calls `step(k)` for warm-up, then for about `seconds`.

    Returns (timed calls, elapsed s, other processes' CPU use meanwhile in cores, or None).
    """
    for k in range(warmup_steps):
        step(k)
    gc.collect()
    clock = time.perf_counter
    busy0, own0 = _system_busy_s(), time.process_time()
    t0 = clock()
    n = 0
    while True:
        step(n)
        n += 1
        elapsed = clock() - t0
        if elapsed >= seconds:
            break
    busy1, own1 = _system_busy_s(), time.process_time()
    foreign = None
    if busy0 is not None and busy1 is not None:
        foreign = max(0.0, ((busy1 - busy0) - (own1 - own0)) / elapsed)
    return n, elapsed, foreign


def _other_note(other: float | None) -> str:
    return "" if other is None else f", other processes used {other:.2f} cpus meanwhile"


def _warning_counts(datas) -> np.ndarray:
    return np.array([int(d.warning.number.sum()) for d in datas], dtype=np.int64)


def machine_info() -> dict:
    affinity = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return {
        "platform": platform.platform(),
        "python": platform.python_version(),
        "cpu_model": cpu_model(),
        "nproc": affinity,
        "cpu_count": os.cpu_count(),
        "mujoco": mujoco.__version__,
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
    }


def _loadavg():
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


def run_benchmark(cfg: BenchConfig, log=None) -> dict:
    """Runs the interleaved measurements; returns the result dict (see `mixline bench env --json`)."""
    from mixline.envs.registry import make_env

    cfg.validate()
    counts = thread_counts(cfg.threads)
    n = cfg.num_envs
    load_before = _loadavg()
    envs, raws = {}, {}
    try:
        for t in counts:
            env = make_env(cfg.task, n, seed=cfg.seed, num_threads=t, **dict(cfg.env))
            env.reset()
            envs[t] = env
        first = envs[counts[0]]
        substeps = first.backend.substeps
        timestep = float(first.mj_model.opt.timestep)
        gen = torch.Generator().manual_seed(cfg.seed)
        bank = [torch.rand((n, first.action_dim), generator=gen) * 2 - 1 for _ in range(64)]
        for t in counts:
            raws[t] = RawStepper(envs[t].mj_model, n, envs[t].backend.substeps, t)

        env_samples = {t: [] for t in counts}
        raw_samples = {t: [] for t in counts}  # raw env-equivalent steps/s
        warnings = {"env": 0, "raw": 0}
        foreign = {"env": {t: [] for t in counts}, "raw": {t: [] for t in counts}}
        ids = np.arange(n)

        def env_slice(t: int, seconds: float, warmup: int):
            env = envs[t]
            before = _warning_counts(env.backend.datas)
            out = _timed(lambda k: env.step(bank[k % len(bank)]), seconds, warmup)
            after = _warning_counts(env.backend.datas)
            # counters restart when a world is reset, so a drop means "reset, then `after` new ones"
            warnings["env"] += int(np.where(after >= before, after - before, after).sum())
            return out

        def raw_slice(t: int, seconds: float, warmup: int):
            env, raw = envs[t], raws[t]
            # The env's current worlds and the controls its action rule would send for the same action
            # bank, so both step the same contacts, poses and motions.
            raw.load(env.get_physics_state(ids), _control_sequence(env, bank))
            out = _timed(raw.step, seconds, warmup)
            warnings["raw"] += int(_warning_counts(raw.datas).sum())  # load() reset the counters
            return out

        slice_s = min(cfg.slice_seconds, cfg.seconds)
        for r in range(cfg.repeats):
            # Alternate the order per repeat, and cut each measurement into slices taken round-robin,
            # so load from other processes hits every configuration about equally.
            order = counts if r % 2 == 0 else counts[::-1]
            kinds = ("env", "raw") if r % 2 == 0 else ("raw", "env")
            configs = [(kind, t) for t in order for kind in kinds]
            acc = {c: [0, 0.0, 0.0] for c in configs}  # steps, elapsed, other processes' cpu-seconds
            seen_other = True
            rnd = 0
            while any(acc[c][1] < cfg.seconds for c in configs):
                for kind, t in (configs if rnd % 2 == 0 else configs[::-1]):
                    a = acc[(kind, t)]
                    if a[1] >= cfg.seconds:
                        continue
                    warm = cfg.warmup_steps if rnd == 0 else min(1, cfg.warmup_steps)
                    fn = env_slice if kind == "env" else raw_slice
                    steps, elapsed, other = fn(t, min(slice_s, cfg.seconds - a[1]), warm)
                    a[0] += steps
                    a[1] += elapsed
                    if other is None:
                        seen_other = False
                    else:
                        a[2] += other * elapsed
                rnd += 1
            if log:
                log(f"repeat {r + 1}/{cfg.repeats}")
            for t in order:
                for kind in kinds:
                    steps, elapsed, other_s = acc[(kind, t)]
                    rate = steps * n / elapsed
                    other = other_s / elapsed if seen_other else None
                    (env_samples if kind == "env" else raw_samples)[t].append(rate)
                    foreign[kind][t].append(other)
                    if log:
                        what = "env steps/s" if kind == "env" else \
                            f"raw env-equiv steps/s ({rate * substeps:.0f} mj_step/s)"
                        log(f"  {kind}  T={t}: {rate:10.0f} {what}, {steps} batch steps in {elapsed:.2f} s"
                            f"{_other_note(other)}")
    finally:
        for raw in raws.values():
            raw.close()
        for env in envs.values():
            env.close()

    env_med = {t: statistics.median(v) for t, v in env_samples.items()}
    raw_med = {t: statistics.median(v) for t, v in raw_samples.items()}
    key = str
    result = {
        "task": cfg.task,
        "num_envs": n,
        "env_overrides": dict(cfg.env),
        "threads": cfg.threads,
        "thread_counts": counts,
        "substeps": substeps,
        "timestep": timestep,
        "machine": {**machine_info(), "loadavg_before": load_before, "loadavg_after": _loadavg()},
        "env_steps_per_s": {key(t): env_med[t] for t in counts},
        "raw_steps_per_s": {key(t): raw_med[t] for t in counts},
        "raw_mj_steps_per_s": {key(t): raw_med[t] * substeps for t in counts},
        "ratio_env_over_raw": {key(t): env_med[t] / raw_med[t] for t in counts},
        "speedup_env": {key(t): env_med[t] / env_med[1] for t in counts},
        "speedup_raw": {key(t): raw_med[t] / raw_med[1] for t in counts},
        # the share of the raw bound's thread scaling the env keeps (= ratio at T / ratio at 1)
        "speedup_env_over_raw": {key(t): (env_med[t] / env_med[1]) / (raw_med[t] / raw_med[1]) for t in counts},
        "repeats": cfg.repeats,
        "seconds": cfg.seconds,
        "warmup_steps": cfg.warmup_steps,
        "slice_seconds": cfg.slice_seconds,
        "env_steps_per_s_best": {key(t): max(env_samples[t]) for t in counts},
        "raw_steps_per_s_best": {key(t): max(raw_samples[t]) for t in counts},
        # MuJoCo warnings raised while timing (e.g. unstable QACC, after which mj_step resets that
        # world); nonzero means some worlds blew up during the measurement.
        "sim_warnings": warnings,
        "samples": {"env_steps_per_s": {key(t): v for t, v in env_samples.items()},
                    "raw_steps_per_s": {key(t): v for t, v in raw_samples.items()},
                    # CPU cores used by other processes during each sample (noise indicator)
                    "other_cpus": {kind: {key(t): v for t, v in d.items()} for kind, d in foreign.items()}},
        "other_cpus_max": _max_or_none(x for d in foreign.values() for v in d.values() for x in v),
    }
    result["bars"] = evaluate_bars(result)
    return result


def _max_or_none(values):
    values = [v for v in values if v is not None]
    return max(values) if values else None


def evaluate_bars(result: dict) -> dict:
    """The issue's two bars, evaluated on this run (they are defined at 64 envs and 2 threads)."""
    t = str(BAR_THREADS)
    at_issue_config = result["num_envs"] == BAR_NUM_ENVS and t in result["env_steps_per_s"]
    bars = {"at_issue_config": at_issue_config}
    if t in result["env_steps_per_s"]:
        ratio = result["ratio_env_over_raw"][t]
        speedup = result["speedup_env_over_raw"][t]
        bars["ratio_env_over_raw"] = {"threads": BAR_THREADS, "value": ratio, "bar": RATIO_BAR,
                                      "pass": ratio >= RATIO_BAR}
        bars["speedup_env_over_raw"] = {"threads": BAR_THREADS, "value": speedup, "bar": SPEEDUP_BAR,
                                        "pass": speedup >= SPEEDUP_BAR}
    return bars


def format_table(result: dict) -> str:
    m = result["machine"]
    lines = [
        f"mixline bench env: {result['task']}, {result['num_envs']} envs, substeps {result['substeps']} "
        f"(timestep {result['timestep']:.6g} s), {result['repeats']} repeats x {result['seconds']:g} s "
        f"(in {result['slice_seconds']:g} s slices), medians",
        f"machine: {m['cpu_model']}, {m['nproc']} cpus, {m['platform']}, mujoco {m['mujoco']}, "
        f"torch {m['torch']}, loadavg {m['loadavg_before']} -> {m['loadavg_after']}",
        "",
        f"{'threads':>7}  {'env steps/s':>12}  {'raw mj_step/s':>14}  {'raw env-eq/s':>13}  "
        f"{'env/raw':>7}  {'speedup env':>11}  {'speedup raw':>11}  {'env/raw speedup':>15}",
    ]
    for t in result["thread_counts"]:
        k = str(t)
        lines.append(f"{t:>7}  {result['env_steps_per_s'][k]:>12.0f}  {result['raw_mj_steps_per_s'][k]:>14.0f}  "
                     f"{result['raw_steps_per_s'][k]:>13.0f}  {result['ratio_env_over_raw'][k]:>7.3f}  "
                     f"{result['speedup_env'][k]:>10.2f}x  {result['speedup_raw'][k]:>10.2f}x  "
                     f"{result['speedup_env_over_raw'][k]:>15.3f}")
    best = ", ".join(f"T={t}: env {result['env_steps_per_s_best'][str(t)]:.0f} / raw "
                     f"{result['raw_steps_per_s_best'][str(t)]:.0f}" for t in result["thread_counts"])
    lines.append(f"best of repeats (env-equiv steps/s): {best}")
    other = result["other_cpus_max"]
    if other is not None:
        quiet = "quiet" if other < 0.1 else "NOT quiet: figures are noisy"
        lines.append(f"other processes used up to {other:.2f} of {m['nproc']} cpus during the samples ({quiet})")
    w = result["sim_warnings"]
    if w["env"] or w["raw"]:
        lines.append(f"note: MuJoCo warnings in the timed worlds (env {w['env']}, raw {w['raw']}); "
                     "unstable worlds are reset by mj_step, which changes their cost")
    bars = result["bars"]
    lines.append("")
    if "ratio_env_over_raw" in bars:
        note = "" if bars["at_issue_config"] else f" (bars are defined at {BAR_NUM_ENVS} envs; informational)"
        for name, label in (("ratio_env_over_raw", "env/raw"),
                            ("speedup_env_over_raw", "env's 1->2 thread speedup / raw's")):
            b = bars[name]
            lines.append(f"bar {label} >= {b['bar']}: {b['value']:.3f} -> {'PASS' if b['pass'] else 'FAIL'}{note}")
    else:
        lines.append(f"bars: not evaluated (they need {BAR_THREADS} threads; ran with {result['threads']})")
    return "\n".join(lines)


__all__ = ["BenchConfig", "RawStepper", "evaluate_bars", "format_table", "machine_info", "run_benchmark",
           "thread_counts"]
