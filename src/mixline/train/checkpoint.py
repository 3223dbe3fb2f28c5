"""Training checkpoints: one torch file with everything a run needs to continue exactly."""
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
    np.random.set_state(d["numpy"])
    random.setstate(d["python"])


def save(path, payload: dict) -> Path:
    with atomic_path(path) as tmp:
        torch.save({"format": FORMAT, **payload}, tmp)
    return Path(path)


def save_policy(path, payload: dict) -> Path:
    """The slim policy checkpoint of a training checkpoint's payload (for shipping under checkpoints/)."""
    slim = {k: payload[k] for k in POLICY_KEYS}
    slim["wait"] = {**slim["wait"], "recent": []}
    with atomic_path(path) as tmp:
        torch.save({"format": POLICY_FORMAT, **slim}, tmp)
    return Path(path)


def load(path, policy_ok: bool = False) -> dict:
    """A training checkpoint (file or run folder); with `policy_ok`, a slim policy checkpoint too."""
    path = Path(path)
    if path.is_dir():
        path = path / "checkpoints" / "latest.pt"
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as err:  # truncated or foreign files
        raise ConfigError(f"checkpoint {path} cannot be read: {err}") from err
    formats = (FORMAT, POLICY_FORMAT) if policy_ok else (FORMAT,)
    if not isinstance(ckpt, dict) or ckpt.get("format") not in formats:
        what = "a mixline training or policy checkpoint" if policy_ok else "a mixline training checkpoint"
        raise ConfigError(f"{path} is not {what} (format {' or '.join(formats)})")
    ckpt["path"] = str(path)
    return ckpt
