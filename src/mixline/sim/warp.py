"""Batched MuJoCo Warp backend: all worlds in one `mujoco_warp.Data`, stepped on a GPU (or Warp's
CPU device, for tests), with the same interface as `CpuBackend`.

The torch buffers (`qpos, qvel, ctrl, site_xpos, site_xmat, sensordata, time` and `extra`) are
views of the Warp arrays (`warp.to_torch`, no copies): the task writes `ctrl` and reads the rest in
place. Warp runs on torch's current CUDA stream, so no synchronisation is needed between them. On a
CUDA device the control step (all substeps and the post-step pass) is captured once in a CUDA graph
and replayed. MuJoCo Warp computes in float32; the buffers are float32 (the CPU backend's are
float64), and task code is written for either.

Contact and constraint buffers are sized from the scene (`buffer_sizes`); MuJoCo Warp flags an
overflow instead of growing them, and `step` raises with the sizes to raise (never wrong physics).
"""
from __future__ import annotations

import contextlib

import mujoco
import numpy as np
import torch

FULL_PHYSICS = int(mujoco.mjtState.mjSTATE_FULLPHYSICS)
INTEGRATION = int(mujoco.mjtState.mjSTATE_INTEGRATION)


def import_warp():
    try:
        import warp
        # Its banner and module-load lines would land in stdout (--json): warnings only.
        warp.config.quiet = True
        if hasattr(warp, "LOG_WARNING"):  # warp >= 1.12 logs by level
            warp.config.log_level = warp.LOG_WARNING
        import mujoco_warp
    except ImportError as err:
        raise ImportError("the GPU backend needs MuJoCo Warp: pip install 'mixline[gpu]' "
                          f"(mujoco-warp and warp-lang); {err}") from err
    return warp, mujoco_warp


def buffer_sizes(model: mujoco.MjModel, contacts_per_world: int | None = None) -> tuple[int, int]:
    """(contacts, constraint rows) per world: a margin over what the scene can need at once.

    Contacts: 4x the contacts of the model's default pose (objects at rest, arms apart), at least
    64; grasps, insertions and falls add a few dozen. Rows: each pyramidal contact of dimension c
    adds 2(c-1) rows (elliptic: c), plus equality, joint-limit and friction rows."""
    d = mujoco.MjData(model)
    mujoco.mj_forward(model, d)
    ncon = contacts_per_world or max(64, 4 * d.ncon)
    condim = int(model.geom_condim.max()) if model.ngeom else 3
    per_contact = condim if model.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC else 2 * (condim - 1)
    limited = int(model.jnt_limited.sum()) + int((model.dof_frictionloss > 0).sum())
    return ncon, ncon * per_contact + 6 * model.neq + limited


def quat_to_mat(q: torch.Tensor) -> torch.Tensor:
    """(..., 4) unit quaternions (w, x, y, z) -> (..., 3, 3) rotation matrices (MuJoCo's mju_quat2Mat)."""
    w, x, y, z = q.unbind(-1)
    return torch.stack([
        w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z,
    ], -1).unflatten(-1, (3, 3))


class WarpBackend:
    """N MuJoCo Warp worlds of one model on one Warp device ("cuda:K" or "cpu")."""

    def __init__(self, model: mujoco.MjModel, num_envs: int, substeps: int, device: str = "cuda",
                 extra: tuple[str, ...] = (), post_step: str = "kinematics",
                 contacts_per_world: int | None = None, rows_per_world: int | None = None,
                 graph: bool = True):
        if post_step not in ("kinematics", "rne"):
            raise ValueError(f"post_step must be 'kinematics' or 'rne', got {post_step!r}")
        if num_envs <= 0:
            raise ValueError(f"num_envs must be positive, got {num_envs}")
        if substeps <= 0:
            raise ValueError(f"substeps must be positive, got {substeps}")
        wp, mjw = import_warp()
        self._wp, self._mjw = wp, mjw
        wp.init()
        self.device = torch.device(device)
        self._wp_device = wp.device_from_torch(self.device)
        self.model, self.num_envs, self.substeps = model, num_envs, substeps
        self.generation = 0  # bumped whenever the worlds change (as CpuBackend)
        self.state_size = mujoco.mj_stateSize(model, FULL_PHYSICS)
        ncon, nrows = buffer_sizes(model, contacts_per_world)
        self.contacts_per_world, self.rows_per_world = ncon, rows_per_world or nrows
        with wp.ScopedDevice(self._wp_device):
            self._m = mjw.put_model(model)
            # From a fresh MjData (no contacts yet): derived quantities come from the device forward below.
            self._d = mjw.put_data(model, mujoco.MjData(model), nworld=num_envs, nconmax=ncon,
                                   njmax=self.rows_per_world)
        self._post = mjw.kinematics if post_step == "kinematics" else mjw.rne_postconstraint
        d = self._d
        t = wp.to_torch
        self.qpos, self.qvel, self.ctrl = t(d.qpos), t(d.qvel), t(d.ctrl)
        self.site_xpos = t(d.site_xpos)
        # mujoco-warp < 4.1 keeps site frames as matrices; 4.1 as quaternions, turned into the
        # matrices the tasks read (MuJoCo's row-major xmat) after every step and forward
        self._site_xquat = None if hasattr(d, "site_xmat") else t(d.site_xquat)
        self.site_xmat = (t(d.site_xmat).view(num_envs, model.nsite, 9) if self._site_xquat is None else
                          torch.zeros((num_envs, model.nsite, 9), dtype=self.site_xpos.dtype, device=self.device))
        self.sensordata, self.time = t(d.sensordata), t(d.time)
        for name in extra:
            if not hasattr(d, name) or hasattr(self, name):
                raise ValueError(f"unknown or duplicate Data field {name!r} for the backend")
            setattr(self, name, t(getattr(d, name)))
        self._overflow = t(d.overflow)
        o = mjw.OverflowType
        self._fatal = (int(o.NEFC) | int(o.NJMAX_NNZ) | int(o.BROADPHASE) | int(o.NARROWPHASE) | int(o.CCD)
                       | int(o.NVMAX))
        self._m.opt.warn_overflow &= ~(int(o.ITERATIONS) | int(o.LS_ITERATIONS))  # as quiet as MuJoCo C
        self._mask = torch.zeros(num_envs, dtype=torch.bool, device=self.device)
        self._graph = None
        self._use_graph = graph and self.device.type == "cuda"
        self._forward()

    # -- hot path ---------------------------------------------------------------------------
    def _launch(self) -> None:
        for _ in range(self.substeps):
            self._mjw.step(self._m, self._d)
        self._post(self._m, self._d)

    def step(self) -> None:
        self.generation += 1
        wp = self._wp
        stream = wp.stream_from_torch(torch.cuda.current_stream(self.device)) if self.device.type == "cuda" else None
        with wp.ScopedDevice(self._wp_device), wp.ScopedStream(stream) if stream else contextlib.nullcontext():
            if not self._use_graph:
                self._launch()
            else:
                if self._graph is None:
                    self._launch()  # compile and warm up outside the capture
                    with wp.ScopedCapture() as cap:
                        self._launch()
                    self._graph = cap.graph
                wp.capture_launch(self._graph)
        self._sync_site_frames()
        self.check_overflow()

    def _sync_site_frames(self) -> None:
        if self._site_xquat is not None:
            self.site_xmat.copy_(quat_to_mat(self._site_xquat).flatten(-2))

    def check_overflow(self) -> None:
        """Raise if a buffer overflowed this step (contacts or constraint rows were dropped).
        Solver iteration limits are flagged too; like MuJoCo C, they are not errors."""
        flags = int(self._overflow.max()) & self._fatal  # one device-to-host read per step
        if flags:
            names = [t.name for t in self._mjw.OverflowType if flags & int(t)]
            raise RuntimeError(
                f"MuJoCo Warp buffer overflow ({', '.join(names)}): the physics of this step is wrong. "
                f"Raise env.sim.contacts_per_world (now {self.contacts_per_world}) for contacts "
                f"(BROADPHASE, NARROWPHASE, CCD) or env.sim.rows_per_world (now {self.rows_per_world}) "
                f"for constraint rows (NEFC, NJMAX_NNZ), e.g. --set env.sim.contacts_per_world=256")

    # -- resets and state -------------------------------------------------------------------
    def _select(self, env_ids) -> tuple[torch.Tensor, object]:
        ids = torch.as_tensor(env_ids, device=self.device).reshape(-1).long()
        self._mask.zero_()
        self._mask[ids] = True
        return ids, self._wp.from_torch(self._mask)

    def _forward(self) -> None:
        # Refresh derived quantities (sites, sensors) of every world; the solver state the next
        # step starts from (qpos, qvel, warm start) is untouched.
        with self._wp.ScopedDevice(self._wp_device):
            self._mjw.forward(self._m, self._d)
        self._sync_site_frames()

    def reset_to(self, env_ids, qpos, qvel, ctrl) -> None:
        """Fresh worlds (time 0, no warm start) at the given joint state and controls."""
        self.generation += 1
        ids, mask = self._select(env_ids)
        with self._wp.ScopedDevice(self._wp_device):
            self._mjw.reset_data(self._m, self._d, reset=mask)
        for buf, val in ((self.qpos, qpos), (self.qvel, qvel), (self.ctrl, ctrl)):
            buf[ids] = torch.as_tensor(val, device=self.device, dtype=buf.dtype)
        self._forward()

    def _states(self, sig: int) -> torch.Tensor:
        size = mujoco.mj_stateSize(self.model, sig)
        out = self._wp.zeros((self.num_envs, size), dtype=self._wp.float32, device=self._wp_device)
        self._mjw.get_state(self._m, self._d, out, sig)
        return self._wp.to_torch(out)

    def _put_states(self, sig: int, states: torch.Tensor, mask) -> None:
        self._mjw.set_state(self._m, self._d, self._wp.from_torch(states.contiguous()), sig, active=mask)

    def get_state(self, env_ids) -> np.ndarray:
        ids = torch.as_tensor(env_ids, device=self.device).reshape(-1).long()
        return self._states(FULL_PHYSICS)[ids].double().cpu().numpy()

    def set_state(self, env_ids, states) -> None:
        self.generation += 1
        ids, mask = self._select(env_ids)
        states = torch.as_tensor(np.asarray(states), dtype=torch.float32, device=self.device)
        if states.shape != (len(ids), self.state_size):
            raise ValueError(f"physics states must have shape ({len(ids)}, {self.state_size}) "
                             f"(mjSTATE_FULLPHYSICS of this model), got {tuple(states.shape)}")
        full = torch.zeros((self.num_envs, self.state_size), dtype=torch.float32, device=self.device)
        full[ids] = states
        with self._wp.ScopedDevice(self._wp_device):
            self._mjw.reset_data(self._m, self._d, reset=mask)
            self._put_states(FULL_PHYSICS, full, mask)
        self._forward()

    def snapshot(self) -> dict[str, np.ndarray]:
        """State of every world (mjSTATE_INTEGRATION, float32) for checkpoints."""
        return {"worlds": self._states(INTEGRATION).double().cpu().numpy()}

    def restore(self, snap: dict[str, np.ndarray]) -> None:
        self.generation += 1
        worlds = torch.as_tensor(np.asarray(snap["worlds"]), dtype=torch.float32, device=self.device)
        size = mujoco.mj_stateSize(self.model, INTEGRATION)
        if worlds.shape != (self.num_envs, size):
            raise ValueError(f"snapshot holds worlds of shape {tuple(worlds.shape)}, this backend needs "
                             f"({self.num_envs}, {size}): different num_envs or model")
        _, mask = self._select(range(self.num_envs))
        with self._wp.ScopedDevice(self._wp_device):
            self._mjw.reset_data(self._m, self._d, reset=mask)
            self._put_states(INTEGRATION, worlds, mask)
            self._mjw.forward(self._m, self._d)
            self._put_states(INTEGRATION, worlds, mask)  # forward may touch the warm start
        self._sync_site_frames()

    def world_data(self, env_id: int) -> mujoco.MjData:
        """One world copied to a host `MjData` (rendering, debugging)."""
        out = mujoco.MjData(self.model)
        self._mjw.get_data_into(out, self.model, self._d, world_id=int(env_id))
        return out

    def close(self) -> None:
        self._graph = None

