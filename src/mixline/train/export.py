"""Loading trained policies and exporting them (TorchScript, ONNX) with their normalizer."""
from __future__ import annotations

import warnings
from pathlib import Path

import torch
from torch import nn

from mixline.algos.ppo import PPOConfig
from mixline.train import checkpoint
from mixline.train.config import TrainConfig


class DeterministicPolicy(nn.Module):
    """Raw observation (N, obs_dim) -> action (N, action_dim) in [-1, 1]: the mean of the trained
    Gaussian, with the model's observation normalizer inside."""

    def __init__(self, model):
        super().__init__()
        self.model = model

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.model(obs).clamp(-1.0, 1.0)


def load_model(ckpt: dict):
    """The ActorCritic of a training checkpoint (in eval mode)."""
    cfg = TrainConfig.from_dict(ckpt["config"])
    spec = ckpt["model_spec"]
    model = PPOConfig.build_model(cfg.ppo, spec["obs_dim"], spec["action_dim"], groups=spec.get("action_groups"))
    model.load_state_dict(ckpt["model"])
    return model.eval(), cfg


def load_policy(path) -> tuple[DeterministicPolicy, TrainConfig, dict]:
    ckpt = checkpoint.load(path, policy_ok=True)
    model, cfg = load_model(ckpt)
    return DeterministicPolicy(model).eval(), cfg, ckpt


def _example(policy: nn.Module) -> torch.Tensor:
    """One zero observation for tracing: PPO policies wrap their model, offline actors are one."""
    from mixline.train.actor import policy_dims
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
