"""Training checkpoints: one torch file with everything a run needs to continue exactly.

Payloads hold only tensors, numbers, strings and containers of them (numpy arrays become tensors),
so they load with `torch.load(weights_only=True)`: a crafted file cannot run code when loaded."""
from __future__ import annotations

import random
from pathlib import Path

import numpy as np
import torch

from mixline.config import ConfigError
from mixline.data.atomic import atomic_path

FORMAT = "mixline-train-v1"
POLICY_FORMAT = "mixline-policy-v1"  # a slim checkpoint: what evaluation and export need, no training state
POLICY_KEYS = ("config", "task", "iteration", "env_steps", "elapsed_s", "model", "model_spec", "wait")


def rng_state() -> dict:
    return {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}


def set_rng_state(d: dict) -> None:
    torch.set_rng_state(d["torch"])
    kind, keys, pos, has_gauss, cached = d["numpy"]
    np.random.set_state((kind, np.asarray(keys, dtype=np.uint32), int(pos), int(has_gauss), float(cached)))
    version, internal, gauss = d["python"]
    random.setstate((version, tuple(internal), gauss))


def _safe(obj):
    """numpy arrays/scalars -> tensors/Python numbers, recursively (weights_only-loadable)."""
    if isinstance(obj, np.ndarray):
        return torch.from_numpy(obj.copy())
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, dict):
        return {k: _safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        out = [_safe(v) for v in obj]
        return tuple(out) if isinstance(obj, tuple) else out
    return obj


def save_raw(path, payload: dict) -> Path:
    """Atomically write `payload` (tensors, numbers, strings, containers) as a weights_only-loadable file."""
    with atomic_path(path) as tmp:
        torch.save(_safe(payload), tmp)
    return Path(path)


def save(path, payload: dict) -> Path:
    return save_raw(path, {"format": FORMAT, **payload})


def save_policy(path, payload: dict) -> Path:
    """The slim policy checkpoint of a training checkpoint's payload (for shipping under checkpoints/)."""
    slim = {k: payload[k] for k in POLICY_KEYS}
    slim["wait"] = {**slim["wait"], "recent": []}
    with atomic_path(path) as tmp:
        torch.save(_safe({"format": POLICY_FORMAT, **slim}), tmp)
    return Path(path)


def load_raw(path) -> dict:
    """A checkpoint file loaded with weights_only=True (code objects refused), with clear errors."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # truncated or foreign files
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise ConfigError(f"checkpoint {path} cannot be read (truncated, foreign, or holding code "
                          f"objects, which are refused): {first}") from err
    if not isinstance(ckpt, dict):
        raise ConfigError(f"{path} is not a mixline checkpoint")
    ckpt["path"] = str(path)
    return ckpt


def load(path, policy_ok: bool = False) -> dict:
    """A training checkpoint (file or run folder); with `policy_ok`, a slim policy checkpoint too."""
    path = Path(path)
    if path.is_dir():
        path = path / "checkpoints" / "latest.pt"
    ckpt = load_raw(path)
    formats = (FORMAT, POLICY_FORMAT) if policy_ok else (FORMAT,)
    if not isinstance(ckpt, dict) or ckpt.get("format") not in formats:
        what = "a mixline training or policy checkpoint" if policy_ok else "a mixline training checkpoint"
        raise ConfigError(f"{path} is not {what} (format {' or '.join(formats)})")
    ckpt["path"] = str(path)
    return ckpt
