"""Running mean/variance normalizer kept inside the model (saved, loaded and exported with it)."""
from __future__ import annotations

import torch
from torch import nn


class RunningNorm(nn.Module):
    """Normalizes (..., dim) inputs by a running mean and variance, then clips to ±clip.

    Statistics are buffers, so `state_dict()` and TorchScript export carry them. They change only
    through `update(x)` (parallel-variance merge of the batch moments), never in `forward`: the
    runner decides when the statistics move (after each PPO update, so a rollout and the update
    that learns from it see the same normalization).

    `eps` is added to the variance: a floor of sqrt(eps) on the std, so inputs that barely vary
    (the joints of an arm locked by wait training) are not blown up into clipped noise."""

    def __init__(self, dim: int, clip: float = 5.0, eps: float = 1e-4):
        super().__init__()
        self.clip, self.eps = float(clip), float(eps)
        self.register_buffer("mean", torch.zeros(dim, dtype=torch.float64))
        self.register_buffer("var", torch.ones(dim, dtype=torch.float64))
        self.register_buffer("count", torch.zeros((), dtype=torch.float64))

    @torch.no_grad()
    def update(self, x: torch.Tensor) -> None:
        x = x.reshape(-1, self.mean.shape[0]).to(torch.float64)
        from mixline import distributed
        if distributed.enabled():  # the batch is every rank's: sum count, Σx, Σx² over ranks
            s = distributed.sum_tensor(torch.cat([torch.tensor([float(x.shape[0])], dtype=x.dtype, device=x.device),
                                                  x.sum(0), (x * x).sum(0)]))
            n, d = int(s[0].item()), x.shape[1]
            if n == 0:
                return
            b_mean = s[1:1 + d] / n
            b_var = (s[1 + d:] / n - b_mean**2).clamp_min(0)
        else:
            n = x.shape[0]
            if n == 0:
                return
            b_mean, b_var = x.mean(0), x.var(0, unbiased=False)
        total = self.count + n
        delta = b_mean - self.mean
        self.mean += delta * n / total
        self.var.copy_((self.var * self.count + b_var * n + delta**2 * self.count * n / total) / total)
        self.count.copy_(total)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        std = torch.sqrt(self.var + self.eps).to(x.dtype)
        return ((x - self.mean.to(x.dtype)) / std).clamp(-self.clip, self.clip)

    def denormalize(self, y: torch.Tensor) -> torch.Tensor:
        return y * torch.sqrt(self.var + self.eps).to(y.dtype) + self.mean.to(y.dtype)
