"""How much of the env layer's per-step cost is cold caches after the physics step.

    python benchmarks/env_cold_cache.py [--compiled] [--num-envs 64] [--calls 200]

Times the env layer's own work (the action check and mapping, `task.evaluate`) three ways, one
thread, zero actions: warm (called back to back), after sweeping a 64 MB buffer (caches
evicted, nothing else changed), and after a physics step of all worlds (`backend.step`, as in
`BatchedEnv.step`). If the third is close to the second and far above the first, the serial part of
an env step is paid mostly in cache misses, not in the number of torch ops.
"""
from __future__ import annotations

import argparse
import time

import numpy as np
import torch

import mixline


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--task", default="coffee/grasp_lift")
    ap.add_argument("--num-envs", type=int, default=64)
    ap.add_argument("--calls", type=int, default=200)
    ap.add_argument("--compiled", action="store_true", help="env.compiled=true")
    args = ap.parse_args()
    env = mixline.make_env(args.task, num_envs=args.num_envs, seed=0, num_threads=1, compiled=args.compiled)
    env.reset()
    task, backend = env.task, env.backend
    zero = torch.zeros(args.num_envs, env.action_dim)
    for _ in range(10):  # warm-up (and compilation)
        env.step(zero)
    sweep = np.ones(8 << 20)  # 64 MB, larger than the caches of the machines we run on

    def evict():
        sweep[::8] += 1.0  # one write per 64-byte line

    def physics():
        backend.step()  # zero actions: the arms hold still, so every call sees about the same state

    parts = {"actions": lambda: task.apply_actions(env._check_actions(zero)), "evaluate": task.evaluate}
    print(f"{args.task}, {args.num_envs} envs, 1 thread{', compiled' if args.compiled else ''}: "
          f"us per call (mean of {args.calls})")
    print(f"  {'part':10s} {'warm':>9s} {'evicted':>9s} {'after physics':>14s}")
    for name, fn in parts.items():
        row = []
        for before in (None, evict, physics):
            total = 0.0
            for _ in range(args.calls):
                if before is not None:
                    before()
                t0 = time.perf_counter()
                fn()
                total += time.perf_counter() - t0
            row.append(1e6 * total / args.calls)
        print(f"  {name:10s} {row[0]:9.1f} {row[1]:9.1f} {row[2]:14.1f}")
    env.close()


if __name__ == "__main__":
    main()
