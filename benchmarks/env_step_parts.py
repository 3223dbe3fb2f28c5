"""Where one coffee env step's time goes, at 64 envs (the issue-2 bench configuration).

    python benchmarks/env_step_parts.py [--threads 2] [--task coffee/grasp_lift] [--compiled]

Times, per batch step (best of 5 rounds of 60 steps): the action check and mapping, `backend.step`
(physics with the post-step kinematics and buffer copies), `task.evaluate`, `task.observe`, and a
whole `BatchedEnv.step`; and, next to `backend.step`, the raw stepper of `mixline bench env` on
the same worlds. Random actions in [-1, 1], seed 0. The sum of the parts falls short of a whole step
by the bookkeeping of `BatchedEnv.step` (fault checks, auto-resets).
"""
from __future__ import annotations

import argparse
import time

import torch

import mixline
from mixline.bench.env_throughput import RawStepper, _control_sequence


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--task", default="coffee/grasp_lift")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--num-envs", type=int, default=64)
    ap.add_argument("--compiled", action="store_true", help="env.compiled=true (compiled during the warm-up)")
    args = ap.parse_args()
    n = args.num_envs
    env = mixline.make_env(args.task, num_envs=n, seed=0, num_threads=args.threads, compiled=args.compiled)
    env.reset()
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


if __name__ == "__main__":
    main()
