"""Soak test: many reset/step cycles with random and adversarial actions on every coffee task.

Each cycle resets all envs and runs `steps` batch steps with one action pattern (cycling through
`PATTERNS`); with `inject`, one world's velocities are set to NaN in the middle of every cycle
(the env must detect, reset and count it). Every step checks that no NaN/inf reaches observations
or rewards. Reports steps,
episodes ended (auto-resets), explicit resets, physics faults the env detected and reset, and the
resident memory after warm-up vs at the end (growth above a few % means a leak).
"""
from __future__ import annotations

import tempfile
import time
from pathlib import Path

TASKS = ("coffee/grasp_lift", "coffee/insert", "coffee/stir", "coffee/full", "locomotion/ant", "locomotion/humanoid")


def _pattern(name: str, step: int, shape, g):
    import torch
    if name == "random":
        return torch.rand(shape, generator=g) * 2 - 1
    if name == "saturated_high":
        return torch.ones(shape)
    if name == "saturated_low":
        return -torch.ones(shape)
    if name == "alternating":  # full-scale reversal every step: the hardest on the joint servos
        return torch.full(shape, 1.0 if step % 2 == 0 else -1.0)
    if name == "random_sign":  # bang-bang noise
        return torch.sign(torch.rand(shape, generator=g) - 0.5)
    raise ValueError(f"unknown action pattern {name!r}")


PATTERNS = ("random", "saturated_high", "saturated_low", "alternating", "random_sign")


def rss_bytes() -> int:
    """Resident set size of this process now (Linux /proc; 0 where unavailable)."""
    try:
        with open("/proc/self/statm") as f:
            import os
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return 0


def _banks(folder: Path, num_envs: int, seed: int, log) -> dict[str, str]:
    """Start banks for insert and stir from the scripted expert (stir starts where insert succeeds)."""
    from mixline.control.banks import build_bank
    grasp = folder / "insert_start.npz"
    build_bank("grasp_lift", grasp, num_envs, num_envs, seed, log)
    stir = folder / "stir_start.npz"
    build_bank("insert", stir, num_envs, num_envs, seed + 10, log)
    return {"coffee/insert": str(grasp), "coffee/stir": str(stir)}


def soak_task(task: str, num_envs: int, cycles: int, steps: int, warmup_cycles: int, seed: int,
              state_bank: str = "", inject: bool = False) -> dict:
    import torch

    from mixline.envs.registry import make_env
    kw = {"state_bank": state_bank} if state_bank else {}
    env = make_env(task, num_envs=num_envs, seed=seed, **kw)
    g = torch.Generator().manual_seed(seed)
    out = {"task": task, "num_envs": num_envs, "cycles": cycles, "steps_per_cycle": steps, "steps": 0,
           "episodes_ended": 0, "explicit_resets": 0, "nonfinite_escaped": 0, "faults_injected": 0}
    rss_warm = 0
    t0 = time.perf_counter()
    try:
        for c in range(cycles):
            if c == warmup_cycles:
                rss_warm = rss_bytes()
            pattern = PATTERNS[c % len(PATTERNS)]
            obs = env.reset()
            out["explicit_resets"] += num_envs
            out["nonfinite_escaped"] += int((~torch.isfinite(obs)).any(1).sum())
            for t in range(steps):
                if inject and t == steps // 2 and hasattr(env.backend, "datas"):  # CPU backend worlds
                    env.backend.datas[c % num_envs].qvel[:] = float("nan")
                    out["faults_injected"] += 1
                obs, reward, _, _, info = env.step(_pattern(pattern, t, (num_envs, env.action_dim), g))
                out["steps"] += num_envs
                bad = (~torch.isfinite(obs)).any(1) | ~torch.isfinite(reward)
                out["nonfinite_escaped"] += int(bad.sum())
                out["episodes_ended"] += int(info["done"].sum())
        out["physics_faults"] = env.physics_faults
        rss_end = rss_bytes()
    finally:
        env.close()
    out["wall_s"] = round(time.perf_counter() - t0, 1)
    out["rss_after_warmup_mb"] = round(rss_warm / 2**20, 1)
    out["rss_end_mb"] = round(rss_end / 2**20, 1)
    out["rss_growth"] = round(rss_end / rss_warm - 1, 4) if rss_warm else None
    return out


def run_soak(tasks=TASKS, num_envs: int = 16, cycles: int = 20, steps: int = 200, warmup_cycles: int = 5,
             seed: int = 0, log=None, inject: bool = True) -> dict:
    if warmup_cycles >= cycles:
        raise ValueError(f"warmup cycles ({warmup_cycles}) must be fewer than cycles ({cycles})")
    from mixline.bench.env_throughput import machine_info
    results = []
    with tempfile.TemporaryDirectory(prefix="mixline_soak_") as tmp:
        banks = _banks(Path(tmp), num_envs, seed, log) if set(tasks) & {"coffee/insert", "coffee/stir"} else {}
        for task in tasks:
            r = soak_task(task, num_envs, cycles, steps, warmup_cycles, seed, banks.get(task, ""), inject)
            if log:
                log(format_row(r))
            results.append(r)
    ok = all(r["nonfinite_escaped"] == 0 and r["physics_faults"] >= r["faults_injected"]
             and (r["rss_growth"] is None or r["rss_growth"] < 0.05) for r in results)
    return {"tasks": results, "patterns": list(PATTERNS), "passed": ok, "machine": machine_info()}


def format_row(r: dict) -> str:
    growth = "n/a" if r["rss_growth"] is None else f"{100 * r['rss_growth']:+.2f}%"
    return (f"{r['task']:<18} {r['steps']:>9} steps {r['episodes_ended']:>6} episodes ended "
            f"{r['explicit_resets']:>6} resets {r['physics_faults']:>4} faults ({r['faults_injected']} injected) "
            f"{r['nonfinite_escaped']:>3} NaN out  "
            f"RSS {r['rss_after_warmup_mb']:.0f} -> {r['rss_end_mb']:.0f} MB ({growth})  {r['wall_s']:.0f} s")


def format_table(result: dict) -> str:
    lines = [format_row(r) for r in result["tasks"]]
    lines.append("PASSED: no NaN escaped, every injected fault detected, memory growth < 5%"
                 if result["passed"] else "FAILED")
    return "\n".join(lines)
