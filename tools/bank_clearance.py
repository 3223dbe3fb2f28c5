"""How close a stir start bank's arms are: per start state the clearance between the arms' wrist
capsules (CoffeeState.arm_clearance), and how many states bring the arms into contact (arm-arm
force > 0 / > 50 N) within 10 steps of Gaussian actions (std SIGMA, clipped), as an exploring
stir policy would.

    python tools/bank_clearance.py STIR_START_BANK [--sigma 0.5] [--envs 64] [--seed 7]
"""
from __future__ import annotations

import argparse
import json

import torch

from mixline.envs.registry import make_env


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("bank")
    ap.add_argument("--sigma", type=float, default=0.5)
    ap.add_argument("--envs", type=int, default=64)
    ap.add_argument("--seed", type=int, default=7)
    args = ap.parse_args()
    torch.set_num_threads(1)
    env = make_env("coffee/stir", num_envs=args.envs, seed=args.seed, num_threads=1, state_bank=args.bank)
    try:
        env.reset()
        clear = env.task.state().arm_clearance.cpu()
        gen = torch.Generator().manual_seed(args.seed)
        peak = torch.zeros(args.envs, dtype=torch.float64)
        for _ in range(10):
            env.step((args.sigma * torch.randn(args.envs, env.action_dim, generator=gen)).clamp(-1, 1))
            peak = torch.maximum(peak, env.task.state().arm_arm_force.cpu())
    finally:
        env.close()
    q = lambda p: round(100 * float(clear.quantile(p)), 2)
    print(json.dumps({"bank": args.bank, "states": args.envs, "clearance_cm": {"min": q(0), "p10": q(0.1),
                      "median": q(0.5)}, "below_2cm": int((clear < 0.02).sum()), "sigma": args.sigma,
                      "touching_after_noise": int((peak > 0).sum()), "above_50N_after_noise": int((peak > 50).sum())}))


if __name__ == "__main__":
    main()
