"""GPU device check (issue 6), run by benchmarks/gpu_check.sh: parity, physics and training
throughput, and a short stage-1 training run, printed as one table and written as JSON.

    python benchmarks/gpu_check.py --out gpu_check.json [--train-minutes 4]

Physics-only: `WarpBackend.step` (substeps + post-step pass, CUDA graph) at each env count, with
the controls held at the home pose plus noise; the clock is read after `torch.cuda.synchronize`.
With PPO: `mixline train --preset gpu` for a few iterations at each env count (its history's
env_steps / elapsed). Training: `mixline train --task coffee/grasp_lift --preset gpu` for
--train-minutes, then `mixline eval` of the result on 256 fresh-seed episodes.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]


def sh(cmd: list[str], timeout: float, env=None) -> tuple[int, str]:
    t0 = time.perf_counter()
    try:
        p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout,
                           env={**os.environ, **(env or {})})
        out, rc = p.stdout + p.stderr, p.returncode
    except subprocess.TimeoutExpired as err:
        out, rc = f"{err.stdout or ''}{err.stderr or ''}\n(timed out after {timeout:.0f} s)", 124
    print(f"$ {' '.join(cmd)}  [{time.perf_counter() - t0:.0f} s, rc {rc}]", file=sys.stderr, flush=True)
    return rc, out


def physics_rate(num_envs: int, steps: int) -> dict:
    from mixline.sim.scene import PhysicsOptions, build_coffee_model
    from mixline.sim.warp import WarpBackend
    from mixline.tasks.coffee import CoffeeConfig

    cfg = CoffeeConfig()
    model = build_coffee_model(PhysicsOptions(timestep=cfg.control_dt / cfg.substeps))
    t0 = time.perf_counter()
    b = WarpBackend(model, num_envs, cfg.substeps, device="cuda")
    home = b.ctrl.clone()
    noise = 0.02 * torch.randn((steps,) + tuple(home.shape), device=b.device)
    b.ctrl.copy_(home + noise[0])
    b.step()  # compile + graph capture
    torch.cuda.synchronize()
    setup = time.perf_counter() - t0
    t0 = time.perf_counter()
    for k in range(steps):
        b.ctrl.copy_(home + noise[k])
        b.step()
    torch.cuda.synchronize()
    dt = time.perf_counter() - t0
    b.close()
    return {"num_envs": num_envs, "control_steps": steps, "substeps": cfg.substeps,
            "env_steps_per_s": num_envs * steps / dt, "setup_s": setup}


def train_rate(num_envs: int, iterations: int, out: Path) -> dict:
    run_dir = out / f"train-rate-{num_envs}"
    rc, log = sh([sys.executable, "-m", "mixline", "train", "--task", "coffee/grasp_lift", "--preset", "gpu",
                  "--set", f"run.num_envs={num_envs}", "--set", f"run.max_iterations={iterations}",
                  "--run-dir", str(run_dir), "--quiet"], timeout=240)
    rows = [json.loads(x) for x in (run_dir / "history.jsonl").read_text().splitlines()] if rc == 0 else []
    if len(rows) < 3:
        return {"num_envs": num_envs, "error": log[-2000:]}
    a, z = rows[1], rows[-1]  # from the end of the first (compiling) iteration
    return {"num_envs": num_envs, "iterations": len(rows),
            "env_steps_per_s": (z["env_steps"] - a["env_steps"]) / (z["elapsed_s"] - a["elapsed_s"])}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="gpu_check.json")
    ap.add_argument("--work", default="runs/gpu_check")
    ap.add_argument("--envs", type=int, nargs="+", default=[1024, 4096, 16384])
    ap.add_argument("--physics-steps", type=int, default=200)
    ap.add_argument("--train-iterations", type=int, default=12, help="per env count, for the PPO rate")
    ap.add_argument("--train-minutes", type=float, default=4.0, help="stage-1 training budget")
    args = ap.parse_args()
    if not torch.cuda.is_available():
        print("gpu_check: no CUDA device visible to torch", file=sys.stderr)
        return 2
    work = ROOT / args.work
    work.mkdir(parents=True, exist_ok=True)
    res = {"gpu": torch.cuda.get_device_name(0), "torch": torch.__version__}
    import mujoco_warp
    import warp
    res.update(mujoco_warp=getattr(mujoco_warp, "__version__", "?"), warp=warp.__version__)

    rc, log = sh([sys.executable, "-m", "pytest", "-q", "tests/test_warp_backend.py"], timeout=300,
                 env={"MIXLINE_WARP_DEVICE": "cuda"})
    res["parity"] = {"passed": rc == 0, "tail": log[-1500:]}
    res["physics"] = [physics_rate(n, args.physics_steps) for n in args.envs]
    res["ppo"] = [train_rate(n, args.train_iterations, work) for n in args.envs]

    run_dir = work / "grasp_lift-gpu"
    rc, log = sh([sys.executable, "-m", "mixline", "train", "--task", "coffee/grasp_lift", "--preset", "gpu",
                  "--set", f"run.max_minutes={args.train_minutes}", "--run-dir", str(run_dir), "--quiet"],
                 timeout=60 * args.train_minutes + 120)
    train = {"rc": rc, "minutes": args.train_minutes}
    hist = run_dir / "history.jsonl"
    if hist.exists():
        last = json.loads(hist.read_text().splitlines()[-1])
        train.update(iterations=last["iteration"], env_steps=last["env_steps"], elapsed_s=last["elapsed_s"],
                     success_rolling=last.get("rollout/success_rolling"))
        rc, log = sh([sys.executable, "-m", "mixline", "eval", str(run_dir / "policy_checkpoint.pt"), "--episodes",
                      "256", "--num-envs", "256", "--seed", "1000", "--device", "cuda", "--json"], timeout=180)
        train["eval"] = json.loads(log[log.index("{"):]) if rc == 0 and "{" in log else {"error": log[-1500:]}
    res["train"] = train
    (ROOT / args.out).write_text(json.dumps(res, indent=2) + "\n")

    print(f"GPU {res['gpu']}, torch {res['torch']}, mujoco_warp {res['mujoco_warp']}, warp {res['warp']}")
    print(f"parity vs CPU backend: {'pass' if res['parity']['passed'] else 'FAIL'}")
    print("| envs | physics env steps/s | PPO training env steps/s |\n|---|---|---|")
    for p, q in zip(res["physics"], res["ppo"]):
        print(f"| {p['num_envs']} | {p['env_steps_per_s']:,.0f} | {q.get('env_steps_per_s', float('nan')):,.0f} |")
    ev = train.get("eval", {})
    print(f"stage 1, gpu preset, {args.train_minutes} min: {train.get('env_steps', 0):,} env steps, "
          f"training success {train.get('success_rolling')}, eval {ev.get('success_rate')} over {ev.get('episodes')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
