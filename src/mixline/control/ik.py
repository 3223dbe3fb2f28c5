"""Batched damped-least-squares inverse kinematics for the Panda's fingertip centre point."""
from __future__ import annotations

import torch

from mixline.sim.kinematics import panda_fk


def _pose_error(q: torch.Tensor, pos: torch.Tensor, rot: torch.Tensor) -> torch.Tensor:
    t = panda_fk(q, tcp=True)
    r = t[:3, :3]
    # Orientation error as half the sum of axis cross products (small-angle rotation vector).
    rot_err = 0.5 * torch.cross(r, rot, dim=0).sum(dim=1)
    return torch.cat([pos - t[:3, 3], rot_err])


def solve_ik(q0: torch.Tensor, pos: torch.Tensor, rot: torch.Tensor, q_low: torch.Tensor, q_high: torch.Tensor,
             iters: int = 100, damping: float = 1e-4, step: float = 1.0) -> tuple[torch.Tensor, torch.Tensor]:
    """Arm joints (N, 7) that put the TCP at `pos` (N, 3) with orientation `rot` (N, 3, 3), both in
    the arm's base frame, starting from q0 and staying inside [q_low, q_high]. Returns (q, error norm)."""
    q = torch.as_tensor(q0, dtype=torch.float64).clone()
    pos, rot = pos.to(q), rot.to(q)
    jac = torch.func.vmap(torch.func.jacrev(_pose_error, argnums=0))
    err_fn = torch.func.vmap(_pose_error)
    eye = torch.eye(6, dtype=q.dtype)
    for _ in range(iters):
        e = err_fn(q, pos, rot)
        j = -jac(q, pos, rot)  # d(error)/dq = -d(pose)/dq
        dq = j.transpose(1, 2) @ torch.linalg.solve(j @ j.transpose(1, 2) + damping * eye, e.unsqueeze(-1))
        q = torch.clamp(q + step * dq.squeeze(-1), q_low.to(q), q_high.to(q))
    return q, err_fn(q, pos, rot).norm(dim=1)
