"""Batched Panda forward kinematics from the DH table (torch; used by the IK controller and tests)."""
from __future__ import annotations

import math

import torch

from mixline.sim.franka import DH, FLANGE_D, HAND_YAW, TCP_OFFSET


def _dh_transform(a: float, d: float, alpha: float, theta: torch.Tensor) -> torch.Tensor:
    """Modified-DH transform Rx(alpha) Tx(a) Rz(theta) Tz(d), batched over theta (..., 4, 4)."""
    ct, st = torch.cos(theta), torch.sin(theta)
    ca, sa = math.cos(alpha), math.sin(alpha)
    zero, one = torch.zeros_like(theta), torch.ones_like(theta)
    rows = (
        (ct, -st, zero, zero + a),
        (st * ca, ct * ca, zero - sa, zero - sa * d),
        (st * sa, ct * sa, zero + ca, zero + ca * d),
        (zero, zero, zero, one),
    )
    return torch.stack([torch.stack(r, dim=-1) for r in rows], dim=-2)


def panda_fk(q: torch.Tensor, tcp: bool = False) -> torch.Tensor:
    """Pose (..., 4, 4) of the flange (or the fingertip centre point) in the arm's base frame.

    `q` holds the 7 arm joint angles in its last dimension (extra finger entries are ignored).
    """
    q = torch.as_tensor(q, dtype=torch.float64)
    t = torch.eye(4, dtype=q.dtype).expand(*q.shape[:-1], 4, 4)
    for i, (a, d, alpha) in enumerate(DH):
        t = t @ _dh_transform(a, d, alpha, q[..., i])
    zero = torch.zeros_like(q[..., 0])
    t = t @ _dh_transform(0.0, FLANGE_D, 0.0, zero)
    if tcp:
        t = t @ _dh_transform(0.0, TCP_OFFSET, 0.0, zero + HAND_YAW)
    return t
