"""Batched damped-least-squares inverse kinematics of the Panda's fingertip centre point (TCP),
with an analytic geometric Jacobian from the DH table and the exact rotation error (log map)."""
from __future__ import annotations

import math

import torch

from mixline.sim.franka import DH, FLANGE_D, HAND_YAW, TCP_OFFSET


# -- small batched SO(3) helpers ---------------------------------------------------------------
def mat_to_quat(r: torch.Tensor) -> torch.Tensor:
    """Rotation matrices (..., 3, 3) -> unit quaternions (..., 4) (w, x, y, z)."""
    m00, m11, m22 = r[..., 0, 0], r[..., 1, 1], r[..., 2, 2]
    t = torch.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1)
    a21, a12, a02, a20, a10, a01 = r[..., 2, 1], r[..., 1, 2], r[..., 0, 2], r[..., 2, 0], r[..., 1, 0], r[..., 0, 1]
    cands = torch.stack([
        torch.stack([t[..., 0], a21 - a12, a02 - a20, a10 - a01], -1),
        torch.stack([a21 - a12, t[..., 1], a10 + a01, a02 + a20], -1),
        torch.stack([a02 - a20, a10 + a01, t[..., 2], a21 + a12], -1),
        torch.stack([a10 - a01, a02 + a20, a21 + a12, t[..., 3]], -1)], -2)
    k = t.argmax(-1, keepdim=True)
    q = torch.gather(cands, -2, k.unsqueeze(-1).expand(*k.shape, 4)).squeeze(-2)
    return q / q.norm(dim=-1, keepdim=True)


def rot_log(r: torch.Tensor) -> torch.Tensor:
    """Rotation vectors (..., 3) of rotation matrices (..., 3, 3) (angle in [0, pi])."""
    q = mat_to_quat(r)
    q = torch.where(q[..., :1] < 0, -q, q)
    v = q[..., 1:]
    s = v.norm(dim=-1, keepdim=True)
    angle = 2 * torch.atan2(s, q[..., :1])
    return v * torch.where(s > 1e-12, angle / s.clamp(min=1e-12), 2.0)


def rot_exp(w: torch.Tensor) -> torch.Tensor:
    """Rotation matrices (..., 3, 3) of rotation vectors (..., 3) (Rodrigues)."""
    th = w.norm(dim=-1, keepdim=True).unsqueeze(-1)
    k = torch.zeros(*w.shape[:-1], 3, 3, dtype=w.dtype, device=w.device)
    k[..., 0, 1], k[..., 0, 2], k[..., 1, 2] = -w[..., 2], w[..., 1], -w[..., 0]
    k = k - k.transpose(-1, -2)
    small = th < 1e-9
    a = torch.where(small, 1.0, torch.sin(th) / th.clamp(min=1e-9))
    b = torch.where(small, 0.5, (1 - torch.cos(th)) / (th * th).clamp(min=1e-18))
    eye = torch.eye(3, dtype=w.dtype, device=w.device)
    return eye + a * k + b * (k @ k)


# -- kinematics ---------------------------------------------------------------------------------
class PandaKinematics:
    """Batched forward kinematics and geometric Jacobian of the Panda TCP (arm base frame), from the
    same DH table the MJCF is generated from (`mixline.sim.franka`)."""

    def __init__(self, dtype=torch.float64, device="cpu"):
        self.dtype, self.device = dtype, device
        consts = []
        for a, d, alpha in DH:  # Rx(alpha) Tx(a), then Rz(theta) Tz(d)
            c = torch.eye(4, dtype=dtype, device=device)
            ca, sa = math.cos(alpha), math.sin(alpha)
            c[1, 1], c[1, 2], c[2, 1], c[2, 2] = ca, -sa, sa, ca
            c[0, 3] = a
            consts.append((c, d))
        self.consts = consts
        tool = torch.eye(4, dtype=dtype, device=device)
        cy, sy = math.cos(HAND_YAW), math.sin(HAND_YAW)
        tool[0, 0], tool[0, 1], tool[1, 0], tool[1, 1] = cy, -sy, sy, cy
        tool[2, 3] = FLANGE_D + TCP_OFFSET
        self.tool = tool

    def fk_jac(self, q: torch.Tensor):
        """q (..., 7) -> TCP position (..., 3), rotation (..., 3, 3), Jacobian (..., 6, 7) [v; w]."""
        shape = q.shape[:-1]
        t = torch.eye(4, dtype=self.dtype, device=self.device).expand(*shape, 4, 4)
        axes, origins = [], []
        ct, st = torch.cos(q), torch.sin(q)
        for i, (c, d) in enumerate(self.consts):
            rz = torch.zeros(*shape, 4, 4, dtype=self.dtype, device=self.device)
            rz[..., 0, 0], rz[..., 0, 1] = ct[..., i], -st[..., i]
            rz[..., 1, 0], rz[..., 1, 1] = st[..., i], ct[..., i]
            rz[..., 2, 2], rz[..., 2, 3], rz[..., 3, 3] = 1.0, d, 1.0
            t = t @ (c @ rz)
            axes.append(t[..., :3, 2])
            origins.append(t[..., :3, 3])
        t = t @ self.tool
        pos, rot = t[..., :3, 3], t[..., :3, :3]
        z = torch.stack(axes, -1)  # (..., 3, 7)
        p = torch.stack(origins, -1)
        jv = torch.linalg.cross(z, pos.unsqueeze(-1) - p, dim=-2)
        return pos, rot, torch.cat([jv, z], -2)


def solve_pose_ik(kin: PandaKinematics, q0: torch.Tensor, pos: torch.Tensor, rot: torch.Tensor,
                  q_low: torch.Tensor, q_high: torch.Tensor, iters: int = 200, damping: float = 1e-3):
    """Batched DLS IK to convergence. The orientation error is the exact rotation vector (log map):
    a small-angle (cross-product) error vanishes at 180 degrees and can stop half a turn off.
    Returns q (..., 7) and the final error norm (...,) (metres + radians)."""
    q = q0.clone()
    eye = torch.eye(6, dtype=q.dtype, device=q.device)
    for _ in range(iters):
        p, r, j = kin.fk_jac(q)
        e = torch.cat([pos - p, rot_log(rot @ r.transpose(-1, -2))], -1)
        e = e * (0.3 / e.norm(dim=-1, keepdim=True).clamp(min=0.3))  # bounded steps from far seeds
        jt = j.transpose(-1, -2)
        dq = (jt @ torch.linalg.solve(j @ jt + damping * eye, e.unsqueeze(-1))).squeeze(-1)
        q = torch.minimum(torch.maximum(q + dq, q_low), q_high)
    p, r, _ = kin.fk_jac(q)
    e = torch.cat([pos - p, rot_log(rot @ r.transpose(-1, -2))], -1)
    return q, e.norm(dim=-1)



_KIN: dict = {}


def solve_ik(q0: torch.Tensor, pos: torch.Tensor, rot: torch.Tensor, q_low: torch.Tensor, q_high: torch.Tensor,
             iters: int = 200, damping: float = 1e-3) -> tuple[torch.Tensor, torch.Tensor]:
    """Arm joints (N, 7) putting the TCP at `pos` (N, 3) with orientation `rot` (N, 3, 3), both in
    the arm's base frame, from q0 and inside [q_low, q_high]. Returns (q, error norm)."""
    q0 = torch.as_tensor(q0, dtype=torch.float64)
    key = (q0.dtype, q0.device)
    if key not in _KIN:
        _KIN[key] = PandaKinematics(q0.dtype, q0.device)
    return solve_pose_ik(_KIN[key], q0, pos.to(q0), rot.to(q0), q_low.to(q0), q_high.to(q0), iters, damping)
