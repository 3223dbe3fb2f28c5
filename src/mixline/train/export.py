"""Exporting trained policies (TorchScript, ONNX) with their normalizer inside."""
from __future__ import annotations

import warnings
from pathlib import Path

import torch
from torch import nn


class DeterministicPolicy(nn.Module):
    """Raw observation (N, obs_dim) -> action (N, action_dim) in [-1, 1]: the mean of the trained
    Gaussian, with the model's observation normalizer inside."""

    def __init__(self, model):
        super().__init__()
        self.model = model

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.model(obs).clamp(-1.0, 1.0)


def policy_dims(policy) -> tuple[int, int]:
    """(obs_dim, action_dim) of a PPO DeterministicPolicy (wrapping its model) or an offline actor."""
    m = policy if hasattr(policy, "obs_dim") else policy.model
    return m.obs_dim, m.action_dim


def _example(policy: nn.Module) -> torch.Tensor:
    """One zero observation for tracing: PPO policies wrap their model, offline actors are one."""
    return torch.zeros(1, policy_dims(policy)[0])


def export_torchscript(policy: nn.Module, path) -> Path:
    """`policy`: raw observation -> action, normalizer inside (DeterministicPolicy, offline actor)."""
    from mixline.data.atomic import atomic_path
    with warnings.catch_warnings():  # torch >= 2.9 flags TorchScript as deprecated; it still works
        warnings.simplefilter("ignore", DeprecationWarning)
        scripted = torch.jit.trace(policy, _example(policy), check_trace=False)
    with atomic_path(path) as tmp:
        scripted.save(str(tmp))
    return Path(path)


def export_onnx(policy: nn.Module, path) -> Path | None:
    """ONNX file, or None when this torch has no working ONNX exporter (it needs `onnx`)."""
    try:
        import onnx  # noqa: F401
    except ImportError:
        return None
    from mixline.data.atomic import atomic_path
    with atomic_path(path) as tmp, warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(policy, (_example(policy),), str(tmp), input_names=["obs"],
                          output_names=["action"], dynamic_axes={"obs": {0: "batch"}, "action": {0: "batch"}},
                          dynamo=False)
    return Path(path)
