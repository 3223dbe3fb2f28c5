"""How far plain MuJoCo scales from 1 to T cores on this machine, whatever schedules it.

    python benchmarks/thread_scaling.py [--task coffee/grasp_lift] [--num-envs 64] [--threads 2]
                                        [--rounds 40] [--slice 0.25] [--json]

The issue-2 speedup bar asks the env to run >= 1.7x faster on 2 threads than on 1; no scheduler can
beat the machine's own scaling. This times `mj_step(m, d, substeps)` on N copies of the task's
worlds (their state after a reset, controls held) four ways:

* `1 thread`: all N worlds in one loop;
* `WorldPool`: the backend's scheduler (and `mixline bench env`'s raw bound), T threads per batch;
* `free threads`: T threads, each looping over its own N/T worlds with no per-batch synchronisation;
* `processes`: T processes, each with its own N/T worlds, free-running (no GIL, nothing shared).

The configurations take turns in slices of `--slice` seconds (order reversed every round), so a
noisy host shifts all of them alike; medians over rounds, and the median of the per-round ratios to
the 1-thread slice of the same round, are printed. Throughput is world-steps/s (control steps of one
world; multiply by substeps for `mj_step` substeps).
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import statistics
import threading
import time

import mujoco

from mixline.bench.env_throughput import RawStepper


def make_worlds(task: str, num_envs: int, count: int, threads: int = 1) -> RawStepper:
    """The bench's raw stepper over `count` MjData at the first `count` states of a freshly reset
    env, its controls held at the reset's (also written into the worlds, for the plain loops)."""
    import mixline

    env = mixline.make_env(task, num_envs=num_envs, seed=0, num_threads=1)
    env.reset()
    ctrl = env.backend.ctrl.numpy()[:count].copy()
    raw = RawStepper(env.mj_model, count, env.backend.substeps, threads)
    raw.load(env.get_physics_state(range(count)), ctrl[None])
    for d, c in zip(raw.datas, ctrl):
        d.ctrl[:] = c
    env.close()
    return raw


def step_until(m, datas, substeps: int, t_end: float) -> int:
    n = 0
    while time.time() < t_end:
        for d in datas:
            mujoco.mj_step(m, d, substeps)
        n += len(datas)
    return n


def process_worker(conn, task: str, num_envs: int, count: int, seconds: float) -> None:
    raw = make_worlds(task, num_envs, count)
    m, substeps, datas = raw.model, raw.substeps, raw.datas
    conn.send("ready")
    while (start := conn.recv()) is not None:
        while time.time() < start:  # a common start time: the processes' slices overlap exactly
            pass
        conn.send(step_until(m, datas, substeps, start + seconds))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--task", default="coffee/grasp_lift")
    ap.add_argument("--num-envs", type=int, default=64)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=40)
    ap.add_argument("--slice", type=float, default=0.25, help="seconds per configuration per round")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    n, T, S = args.num_envs, args.threads, args.slice
    if not (1 <= T <= n and n % T == 0):
        raise SystemExit(f"--threads ({T}) must divide --num-envs ({n})")
    raw = make_worlds(args.task, n, n, T)
    m, substeps, datas = raw.model, raw.substeps, raw.datas
    ctx = mp.get_context("spawn")  # no fork of a process that holds torch's thread pools
    pipes = []
    for _ in range(T):
        parent, child = ctx.Pipe()
        ctx.Process(target=process_worker, args=(child, args.task, n, n // T, S), daemon=True).start()
        pipes.append(parent)
    for p in pipes:
        p.recv()

    def world_pool():  # exactly the raw bound of `mixline bench env`
        t_end, count = time.time() + S, 0
        while time.time() < t_end:
            raw.step(count)
            count += n
        return count

    def free_threads():
        counts = [0] * T

        def run(k):
            counts[k] = step_until(m, datas[k::T], substeps, time.time() + S)
        threads = [threading.Thread(target=run, args=(k,)) for k in range(T)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        return sum(counts)

    def processes():
        start = time.time() + 0.02
        for p in pipes:
            p.send(start)
        return sum(p.recv() for p in pipes)

    configs = {"1 thread": lambda: step_until(m, datas, substeps, time.time() + S),
               "WorldPool": world_pool, "free threads": free_threads, "processes": processes}
    samples = {k: [] for k in configs}
    for r in range(args.rounds):
        for k in (list(configs) if r % 2 == 0 else list(reversed(configs))):
            samples[k].append(configs[k]() / S)
    for p in pipes:
        p.send(None)
    raw.close()
    base = samples["1 thread"]
    out = {"task": args.task, "num_envs": n, "threads": T, "rounds": args.rounds, "slice_seconds": S,
           "world_steps_per_s": {k: statistics.median(v) for k, v in samples.items()},
           "speedup_of_medians": {k: statistics.median(v) / statistics.median(base) for k, v in samples.items()},
           "speedup_per_round_median": {k: statistics.median(a / b for a, b in zip(v, base))
                                        for k, v in samples.items()}}
    if args.json:
        print(json.dumps(out, indent=2))
        return
    print(f"{args.task}, {n} worlds x {substeps} substeps, {T} threads/processes, "
          f"{args.rounds} rounds of {S} s slices")
    print(f"  {'scheduler':13s} {'world-steps/s':>13s} {'speedup':>8s} {'per-round':>10s}")
    for k in configs:
        print(f"  {k:13s} {out['world_steps_per_s'][k]:13.0f} {out['speedup_of_medians'][k]:7.2f}x "
              f"{out['speedup_per_round_median'][k]:9.2f}x")


if __name__ == "__main__":
    main()
