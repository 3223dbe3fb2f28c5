"""State banks: full physics states saved from successful stage ends, used as the reset
distribution of the next stage.

On disk: a NumPy `.npz` (no pickles) with `states` (K, nstate) in MuJoCo's mjSTATE_FULLPHYSICS
layout, the controller's joint `targets` (K, n_targets) at those states, and a JSON `meta` string
holding the model signature the states belong to plus free-form provenance.
"""
from __future__ import annotations

import hashlib
import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import mujoco
import numpy as np

from mixline.config import ConfigError
from mixline.data.atomic import atomic_path

FULL_PHYSICS = mujoco.mjtState.mjSTATE_FULLPHYSICS


def model_signature(m: mujoco.MjModel) -> dict:
    """What a physics state depends on: sizes, the state layout and the names of the joints."""
    names = ",".join(m.joint(i).name for i in range(m.njnt))
    return {"nq": int(m.nq), "nv": int(m.nv), "na": int(m.na), "nu": int(m.nu),
            "nstate": int(mujoco.mj_stateSize(m, FULL_PHYSICS)),
            "joints_sha1": hashlib.sha1(names.encode()).hexdigest()}


@dataclass
class StateBank:
    states: np.ndarray
    targets: np.ndarray
    signature: dict
    info: dict = field(default_factory=dict)

    def __post_init__(self):
        self.states = np.asarray(self.states, dtype=np.float64)
        self.targets = np.asarray(self.targets, dtype=np.float64)
        if self.states.ndim != 2 or len(self.states) == 0:
            raise ConfigError(f"state bank needs a non-empty (K, nstate) array of states, got {self.states.shape}")
        if self.states.shape[1] != self.signature["nstate"]:
            raise ConfigError(f"state bank rows have {self.states.shape[1]} values, the model's state has "
                              f"{self.signature['nstate']}")
        if self.targets.ndim != 2 or len(self.targets) != len(self.states):
            raise ConfigError(f"state bank targets {self.targets.shape} do not match {len(self.states)} states")
        if not (np.isfinite(self.states).all() and np.isfinite(self.targets).all()):
            raise ConfigError("state bank contains NaN or inf")

    def __len__(self) -> int:
        return len(self.states)

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        meta = json.dumps({"format": "mixline.state_bank/1", "signature": self.signature, "info": self.info})
        with atomic_path(path) as tmp, open(tmp, "wb") as f:
            np.savez(f, states=self.states, targets=self.targets, meta=np.array(meta))
        return path

    @classmethod
    def load(cls, path: str | Path, model: mujoco.MjModel | None = None) -> StateBank:
        """Reads a bank; with `model`, checks that its states belong to that model."""
        path = Path(path)
        if not path.is_file():
            raise ConfigError(f"state bank '{path}': no such file")
        try:
            with np.load(path, allow_pickle=False) as z:
                states, targets, meta = z["states"], z["targets"], json.loads(str(z["meta"]))
        except (zipfile.BadZipFile, ValueError, KeyError, EOFError, OSError) as err:
            raise ConfigError(f"state bank '{path}' is truncated or not a state bank ({err})") from None
        if meta.get("format") != "mixline.state_bank/1":
            raise ConfigError(f"state bank '{path}': unknown format {meta.get('format')!r}")
        bank = cls(states, targets, meta["signature"], meta.get("info", {}))
        if model is not None:
            want = model_signature(model)
            if bank.signature != want:
                diff = {k: (bank.signature.get(k), v) for k, v in want.items() if bank.signature.get(k) != v}
                raise ConfigError(f"state bank '{path}' was saved for another model (bank vs model: {diff})")
        return bank

    @classmethod
    def from_env(cls, env, env_ids, info: dict | None = None) -> StateBank:
        """The current physics states and joint targets of `env_ids` of a coffee env."""
        import torch
        ids = torch.as_tensor(env_ids).reshape(-1)
        return cls(env.backend.get_state(ids), env.task.targets[ids.to(env.task.device)].cpu().numpy(),
                   model_signature(env.mj_model), info or {})
