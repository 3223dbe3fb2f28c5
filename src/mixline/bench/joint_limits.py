"""How far the simulated Pandas go past their published joint ranges (REFERENCE.md §4).

Uniform random actions on a batch of coffee envs: the arms flail into the table, the shelves, the
objects and each other, which is where soft joint limits give way. After every control step the
excess of each joint beyond [q_min, q_max] (fingers: [0, 0.04] m) is recorded; the result is the
worst excess per joint over all worlds and steps."""
from __future__ import annotations

import numpy as np
import torch

from mixline.sim import franka
from mixline.sim.scene import ARMS

ARM_BAR_RAD = 0.01  # issue bars: no arm joint more than this past its range
FINGER_BAR_M = 0.002  # no finger more than this


def published_range() -> tuple[np.ndarray, np.ndarray]:
    """(low, high) of one arm's 7 joints and 2 fingers."""
    return (np.concatenate([franka.Q_MIN, [0.0, 0.0]]),
            np.concatenate([franka.Q_MAX, [franka.FINGER_MAX, franka.FINGER_MAX]]))


def worst_excess(env, steps: int, seed: int = 0) -> np.ndarray:
    """(arms, 9): the largest excess past the published range of each joint (rad; fingers m)."""
    m = env.mj_model
    cols = [[m.jnt_qposadr[m.joint(name).id] for name in franka.arm_joint_names(arm)] for arm in ARMS]
    low, high = published_range()
    g = torch.Generator().manual_seed(seed)
    env.reset()
    worst = np.zeros((len(ARMS), len(low)))
    for _ in range(steps):
        env.step(torch.rand((env.num_envs, env.action_dim), generator=g) * 2 - 1)
        qpos = env.backend.qpos.numpy()
        for k, c in enumerate(cols):
            q = qpos[:, c]
            worst[k] = np.maximum(worst[k], np.maximum(low - q, q - high).max(0))
    return worst


def run_check(task: str = "coffee/grasp_lift", num_envs: int = 16, steps: int = 300, seeds=(0,),
              grippers=("learned", "auto")) -> dict:
    from mixline.envs.registry import make_env
    rows = []
    for gripper in grippers:
        for seed in seeds:
            env = make_env(task, num_envs=num_envs, seed=seed, gripper=gripper)
            try:
                w = worst_excess(env, steps, seed)
            finally:
                env.close()
            rows.append({"gripper": gripper, "seed": seed, "arm_max_rad": float(w[:, :7].max()),
                         "finger_max_m": float(w[:, 7:].max()),
                         "per_joint": {arm.rstrip("/"): [round(float(x), 6) for x in row]
                                       for arm, row in zip(ARMS, w)}})
    arm = max(r["arm_max_rad"] for r in rows)
    finger = max(r["finger_max_m"] for r in rows)
    return {"task": task, "num_envs": num_envs, "steps": steps, "runs": rows,
            "arm_max_rad": arm, "finger_max_m": finger, "arm_bar_rad": ARM_BAR_RAD,
            "finger_bar_m": FINGER_BAR_M, "passed": arm <= ARM_BAR_RAD and finger <= FINGER_BAR_M}


def format_table(r: dict) -> str:
    lines = [f"joint limits under uniform random actions: {r['task']}, {r['num_envs']} envs x {r['steps']} steps"]
    for row in r["runs"]:
        lines.append(f"  gripper {row['gripper']:7s} seed {row['seed']}: arm {row['arm_max_rad']:.4f} rad, "
                     f"finger {1000 * row['finger_max_m']:.2f} mm past range")
    lines.append(f"worst: arm {r['arm_max_rad']:.4f} rad (bar {r['arm_bar_rad']}), finger "
                 f"{1000 * r['finger_max_m']:.2f} mm (bar {1000 * r['finger_bar_m']:.0f}): "
                 f"{'PASS' if r['passed'] else 'FAIL'}")
    return "\n".join(lines)
