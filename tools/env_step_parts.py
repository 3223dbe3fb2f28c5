"""Where one coffee env step's time goes, at 64 envs (the issue-2 bench configuration).

    python tools/env_step_parts.py [--threads 2] [--task coffee/grasp_lift] [--compiled] [--cold-cache]

Times, per batch step (best of 5 rounds of 60 steps): the action check and mapping, `backend.step`
(physics with the post-step kinematics and buffer copies), `task.evaluate`, `task.observe`, and a
whole `BatchedEnv.step`; and, next to `backend.step`, the raw stepper of `mixline bench env` on
the same worlds. Random actions in [-1, 1], seed 0. The sum of the parts falls short of a whole step
by the bookkeeping of `BatchedEnv.step` (fault checks, auto-resets).

`--cold-cache` instead times the env layer's own work (the action check and mapping,
`task.evaluate`) three ways, zero actions, mean of 200 calls: warm (called back to back), after
sweeping a 64 MB buffer (caches evicted, nothing else changed), and after a physics step of all
worlds (`backend.step`, as in `BatchedEnv.step`). If the third is close to the second and far above
the first, the serial part of an env step is paid mostly in cache misses, not in torch ops.
"""
from __future__ import annotations

import argparse
import time

import numpy as np
import torch

import mixline
from mixline.bench.env_throughput import RawStepper, _control_sequence


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--task", default="coffee/grasp_lift")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--num-envs", type=int, default=64)
    ap.add_argument("--compiled", action="store_true", help="env.compiled=true (compiled during the warm-up)")
    ap.add_argument("--cold-cache", action="store_true", help="warm vs evicted vs after-physics cost of the env layer")
    args = ap.parse_args()
    n = args.num_envs
    env = mixline.make_env(args.task, num_envs=n, seed=0, num_threads=args.threads, compiled=args.compiled)
    env.reset()
    if args.cold_cache:
        return cold_cache(env, args)
    g = torch.Generator().manual_seed(0)
    acts = [torch.rand(n, env.action_dim, generator=g) * 2 - 1 for _ in range(50)]
    task, backend = env.task, env.backend
    for k in range(30):
        env.step(acts[k % 50])
    raw = RawStepper(backend.model, n, backend.substeps, args.threads)
    raw.load(env.get_physics_state(range(n)), _control_sequence(env, acts[:8]))
    clock, steps, best = time.perf_counter, 60, {}
    for _ in range(5):
        t = dict.fromkeys(("actions", "backend.step", "evaluate", "observe"), 0.0)
        for k in range(steps):
            t0 = clock()
            task.apply_actions(env._check_actions(acts[k % 50]))
            t1 = clock()
            backend.step()
            t2 = clock()
            task.evaluate()
            t3 = clock()
            task.observe()
            t4 = clock()
            for key, dt in zip(t, (t1 - t0, t2 - t1, t3 - t2, t4 - t3)):
                t[key] += dt
        t0 = clock()
        for k in range(steps):
            env.step(acts[k % 50])
        t["BatchedEnv.step"] = clock() - t0
        t0 = clock()
        for k in range(steps):
            raw.step(k)
        t["raw stepper"] = clock() - t0
        for key, v in t.items():
            best[key] = min(best.get(key, float("inf")), 1e3 * v / steps)
    print(f"{args.task}, {n} envs, {args.threads} threads{', compiled' if args.compiled else ''}: "
          "ms per batch step (best of 5)")
    for key, v in best.items():
        print(f"  {key:16s} {v:7.3f}")
    raw.close()
    env.close()


def cold_cache(env, args, calls: int = 200) -> None:
    task, backend = env.task, env.backend
    zero = torch.zeros(env.num_envs, env.action_dim)
    for _ in range(10):  # warm-up (and compilation)
        env.step(zero)
    sweep = np.ones(8 << 20)  # 64 MB, larger than the caches of the machines we run on

    def evict():
        sweep[::8] += 1.0  # one write per 64-byte line

    def physics():
        backend.step()  # zero actions: the arms hold still, so every call sees about the same state

    parts = {"actions": lambda: task.apply_actions(env._check_actions(zero)), "evaluate": task.evaluate}
    print(f"{args.task}, {env.num_envs} envs, {args.threads} threads{', compiled' if args.compiled else ''}: "
          f"us per call (mean of {calls})")
    print(f"  {'part':10s} {'warm':>9s} {'evicted':>9s} {'after physics':>14s}")
    for name, fn in parts.items():
        row = []
        for before in (None, evict, physics):
            total = 0.0
            for _ in range(calls):
                if before is not None:
                    before()
                t0 = time.perf_counter()
                fn()
                total += time.perf_counter() - t0
            row.append(1e6 * total / calls)
        print(f"  {name:10s} {row[0]:9.1f} {row[1]:9.1f} {row[2]:14.1f}")
    env.close()


if __name__ == "__main__":
    main()
