"""Training checkpoints: one torch file with everything a run needs to continue exactly."""
from __future__ import annotations

import random
from pathlib import Path

import numpy as np
import torch

from mixline.data.atomic import atomic_path

FORMAT = "mixline-train-v1"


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


def load(path) -> dict:
    path = Path(path)
    if path.is_dir():
        path = path / "checkpoints" / "latest.pt"
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as err:  # truncated or foreign files
        raise ValueError(f"checkpoint {path} cannot be read: {err}") from err
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise ValueError(f"{path} is not a mixline training checkpoint (format {FORMAT})")
    ckpt["path"] = str(path)
    return ckpt
