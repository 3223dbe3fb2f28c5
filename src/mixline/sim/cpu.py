"""Batched CPU backend: N independent MuJoCo worlds stepped by a pool of threads.

MuJoCo's Python bindings release the GIL inside `mj_step`, so T threads step T disjoint chunks of
worlds in parallel. Per control step each world costs one `mj_step(nstep=substeps)` call plus a few
array copies into shared numpy buffers, which torch sees without copies (`torch.from_numpy`).
"""
from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

import mujoco
import numpy as np
import torch

FULL_PHYSICS = mujoco.mjtState.mjSTATE_FULLPHYSICS
# Everything mj_step reads (physics, controls, applied forces, solver warm start): restoring it
# continues a world bit-for-bit.
INTEGRATION = mujoco.mjtState.mjSTATE_INTEGRATION


class WorldPool:
    """Runs `fn(block_of_world_ids)` over all worlds on T threads, the calling thread included.

    Worlds are handed out in small blocks from a shared iterator (next() is atomic under the GIL):
    waking a pool thread costs 0.1-0.8 ms on a VM, and a static split leaves one thread idle while
    the other finishes its chunk."""

    def __init__(self, num_worlds: int, num_threads: int, block: int = 4):
        self.num_threads = max(1, min(num_threads, num_worlds))
        self.blocks = [b for b in np.array_split(np.arange(num_worlds), max(1, num_worlds // block)) if len(b)]
        self._pool = ThreadPoolExecutor(self.num_threads - 1) if self.num_threads > 1 else None

    def run(self, fn) -> None:
        blocks = iter(self.blocks)

        def work():
            for ids in blocks:
                fn(ids)

        if self._pool is None:
            return work()
        futures = [self._pool.submit(work) for _ in range(self.num_threads - 1)]
        work()
        for f in futures:
            f.result()

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None


def default_threads() -> int:
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1)


class CpuBackend:
    """Owns N `MjData` copies of one model and the torch-visible buffers of their state.

    Buffers (leading dim N, float64, shared with numpy): `qpos, qvel, ctrl, site_xpos, site_xmat,
    sensordata, time`. `ctrl` is read at every `step()`; the others are written after it.
    `generation` counts the changes of the worlds, so a reader can tell a cached read is current.
    """

    device = torch.device("cpu")

    def __init__(self, model: mujoco.MjModel, num_envs: int, substeps: int, num_threads: int | None = None,
                 extra: tuple[str, ...] = (), post_step: str = "kinematics"):
        """`extra`: further MjData arrays to expose as (N, ...) buffers (e.g. "cfrc_ext", "cinert").
        `post_step` after the substeps: "kinematics" (mj_kinematics: site poses match the returned
        qpos) or "rne" (mj_rnePostConstraint: contact/COM forces, positions as mj_step left them,
        which is what Gymnasium's MuJoCo envs do)."""
        if post_step not in ("kinematics", "rne"):
            raise ValueError(f"post_step must be 'kinematics' or 'rne', got {post_step!r}")
        self._post = mujoco.mj_kinematics if post_step == "kinematics" else mujoco.mj_rnePostConstraint
        if num_envs <= 0:
            raise ValueError(f"num_envs must be positive, got {num_envs}")
        if substeps <= 0:
            raise ValueError(f"substeps must be positive, got {substeps}")
        self.model = model
        self.num_envs = num_envs
        self.generation = 0  # bumped whenever the worlds change (step, resets, restore)
        self.substeps = substeps
        self.num_threads = min(num_threads or default_threads(), num_envs)
        self.datas = [mujoco.MjData(model) for _ in range(num_envs)]
        self.state_size = mujoco.mj_stateSize(model, FULL_PHYSICS)
        m = model
        self._np = {
            "qpos": np.zeros((num_envs, m.nq)),
            "qvel": np.zeros((num_envs, m.nv)),
            "ctrl": np.zeros((num_envs, m.nu)),
            "site_xpos": np.zeros((num_envs, m.nsite, 3)),
            "site_xmat": np.zeros((num_envs, m.nsite, 9)),
            "sensordata": np.zeros((num_envs, m.nsensordata)),
            "time": np.zeros(num_envs),  # a world MuJoCo reset after diverging jumps back to 0
        }
        probe = mujoco.MjData(model)
        for name in extra:
            if not hasattr(probe, name) or name in self._np:
                raise ValueError(f"unknown or duplicate MjData field {name!r} for the backend")
            self._np[name] = np.zeros((num_envs, *np.shape(getattr(probe, name))))
        self._extra = tuple(extra)
        for name, arr in self._np.items():
            setattr(self, name, torch.from_numpy(arr))
        self._pool = WorldPool(num_envs, self.num_threads)
        # Per-world views of the MjData arrays, fetched once (attribute access costs per call).
        self._views = [(d, d.ctrl, d.qpos, d.qvel, d.site_xpos, d.site_xmat, d.sensordata) for d in self.datas]
        self._extra_views = [tuple(getattr(d, f) for f in self._extra) for d in self.datas]
        for d in self.datas:
            mujoco.mj_forward(m, d)
        self._gather(range(num_envs))

    # -- hot path ---------------------------------------------------------------------------
    def _gather(self, ids) -> None:
        b = self._np
        qpos, qvel, sx, sm, sd, t = b["qpos"], b["qvel"], b["site_xpos"], b["site_xmat"], b["sensordata"], b["time"]
        for i in ids:
            d, _, dq, dv, dsx, dsm, dsd = self._views[i]
            qpos[i] = dq
            qvel[i] = dv
            sx[i] = dsx
            sm[i] = dsm
            sd[i] = dsd
            t[i] = d.time
        if self._extra:
            bufs = [b[f] for f in self._extra]
            for i in ids:
                for buf, src in zip(bufs, self._extra_views[i]):
                    buf[i] = src

    def _step_block(self, ids) -> None:
        m, ctrl, n, views, post = self.model, self._np["ctrl"], self.substeps, self._views, self._post
        for i in ids:
            d, dctrl = views[i][0], views[i][1]
            dctrl[:] = ctrl[i]
            mujoco.mj_step(m, d, n)
            # mj_step leaves position-dependent quantities at the start of its last substep;
            # "kinematics" refreshes them so site poses match the returned qpos.
            post(m, d)
        self._gather(ids)

    def step(self) -> None:
        self.generation += 1
        self._pool.run(self._step_block)

    # -- resets and state -------------------------------------------------------------------
    def reset_to(self, env_ids, qpos: np.ndarray, qvel: np.ndarray, ctrl: np.ndarray) -> None:
        """Fresh worlds (time 0, no warm start) at the given joint state and controls."""
        self.generation += 1
        m = self.model
        for k, i in enumerate(_as_ids(env_ids)):
            d = self.datas[i]
            mujoco.mj_resetData(m, d)
            d.qpos[:] = qpos[k]
            d.qvel[:] = qvel[k]
            d.ctrl[:] = ctrl[k]
            mujoco.mj_forward(m, d)
            self._np["ctrl"][i] = ctrl[k]
        self._gather(_as_ids(env_ids))

    def get_state(self, env_ids) -> np.ndarray:
        ids = _as_ids(env_ids)
        out = np.empty((len(ids), self.state_size))
        for k, i in enumerate(ids):
            mujoco.mj_getState(self.model, self.datas[i], out[k], FULL_PHYSICS)
        return out

    def set_state(self, env_ids, states: np.ndarray) -> None:
        self.generation += 1
        ids = _as_ids(env_ids)
        states = np.asarray(states, dtype=np.float64)
        if states.shape != (len(ids), self.state_size):
            raise ValueError(f"physics states must have shape ({len(ids)}, {self.state_size}) "
                             f"(mjSTATE_FULLPHYSICS of this model), got {states.shape}")
        m = self.model
        for k, i in enumerate(ids):
            d = self.datas[i]
            mujoco.mj_resetData(m, d)
            mujoco.mj_setState(m, d, states[k], FULL_PHYSICS)
            mujoco.mj_forward(m, d)
        self._gather(ids)

    def snapshot(self) -> dict[str, np.ndarray]:
        """Exact state of every world and of the torch-visible buffers (for checkpoints)."""
        size = mujoco.mj_stateSize(self.model, INTEGRATION)
        worlds = np.empty((self.num_envs, size))
        for i, d in enumerate(self.datas):
            mujoco.mj_getState(self.model, d, worlds[i], INTEGRATION)
        return {"worlds": worlds, **{k: v.copy() for k, v in self._np.items()}}

    def restore(self, snap: dict[str, np.ndarray]) -> None:
        """Inverse of `snapshot`: later steps repeat those after the snapshot bit-for-bit."""
        self.generation += 1
        worlds = np.asarray(snap["worlds"], dtype=np.float64)
        size = mujoco.mj_stateSize(self.model, INTEGRATION)
        if worlds.shape != (self.num_envs, size):
            raise ValueError(f"snapshot holds worlds of shape {worlds.shape}, this backend needs "
                             f"({self.num_envs}, {size}): different num_envs or model")
        m = self.model
        for i, d in enumerate(self.datas):
            mujoco.mj_resetData(m, d)
            mujoco.mj_setState(m, d, worlds[i], INTEGRATION)
            mujoco.mj_forward(m, d)
            mujoco.mj_setState(m, d, worlds[i], INTEGRATION)  # forward may touch the warm start
        for k, v in self._np.items():
            v[...] = snap[k]

    def world_data(self, env_id: int) -> mujoco.MjData:
        """World `env_id` itself (rendering, debugging; do not step it)."""
        return self.datas[int(env_id)]

    def close(self) -> None:
        self._pool.close()


def _as_ids(env_ids) -> np.ndarray:
    if isinstance(env_ids, torch.Tensor):
        env_ids = env_ids.detach().cpu().numpy()
    return np.asarray(env_ids, dtype=np.int64).reshape(-1)
