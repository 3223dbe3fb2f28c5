"""Task names -> env factories, and `make_env`."""
from __future__ import annotations

import difflib

from mixline.config import ConfigError, apply_overrides


def _make_coffee(stage: str):
    def factory(num_envs: int, seed: int, device: str, overrides: dict, sim: dict | None):
        from mixline.envs.batched import BatchedEnv
        from mixline.sim.scene import PhysicsOptions, build_coffee_model
        from mixline.tasks.coffee import STAGE_DEFAULTS, CoffeeConfig, CoffeeTask

        cfg = apply_overrides(CoffeeConfig(), {**STAGE_DEFAULTS[stage], **overrides}, where="env config")
        model = build_coffee_model(PhysicsOptions(timestep=cfg.control_dt / cfg.substeps))
        starts = None
        if cfg.state_bank:  # read and checked against the model here: the task takes arrays
            from mixline.data.state_bank import StateBank
            bank = StateBank.load(cfg.state_bank, model)
            starts = (bank.states, bank.targets)
        backend = _backend(model, num_envs, cfg.substeps, cfg.num_threads, device, sim)
        return BatchedEnv(CoffeeTask(cfg, backend, starts), backend, seed=seed, name=f"coffee/{stage}")
    return factory


def _make_locomotion(robot: str):
    def factory(num_envs: int, seed: int, device: str, overrides: dict, sim: dict | None):
        from mixline.envs.batched import BatchedEnv
        from mixline.tasks.locomotion import ROBOT_DEFAULTS, LocomotionConfig, LocomotionTask, build_model
        from mixline.tasks.locomotion.task import EXTRA_FIELDS

        cfg = apply_overrides(LocomotionConfig(), {"robot": robot, **ROBOT_DEFAULTS[robot], **overrides},
                              where="env config")
        backend = _backend(build_model(robot), num_envs, cfg.frame_skip, cfg.num_threads, device, sim,
                           extra=EXTRA_FIELDS[robot], post_step="rne")
        return BatchedEnv(LocomotionTask(cfg, backend), backend, seed=seed, name=f"locomotion/{robot}")
    return factory


def _backend(model, num_envs: int, substeps: int, num_threads: int, device: str, sim: dict | None = None,
             **backend_kw):
    """device "cpu": MuJoCo C worlds on threads; "cuda[:K]": MuJoCo Warp on that GPU; "warp-cpu":
    MuJoCo Warp on its CPU device (parity tests). `sim`: Warp buffer sizes
    (contacts_per_world, rows_per_world) and graph (CUDA graph capture, default true)."""
    import torch

    if not isinstance(num_envs, int) or isinstance(num_envs, bool) or num_envs <= 0:
        raise ConfigError(f"num_envs must be a positive integer, got {num_envs!r}")
    sim = dict(sim or {})
    unknown = set(sim) - {"contacts_per_world", "rows_per_world", "graph"}
    if unknown:
        raise ConfigError(f"unknown env.sim key(s) {sorted(unknown)} (known: contacts_per_world, "
                          "rows_per_world, graph)")
    if device == "warp-cpu" or torch.device(device).type == "cuda":
        from mixline.sim.warp import WarpBackend
        if device != "warp-cpu" and not torch.cuda.is_available():
            raise ConfigError(f"device '{device}': no CUDA device is visible to torch")
        return WarpBackend(model, num_envs, substeps, "cpu" if device == "warp-cpu" else device, **sim,
                           **backend_kw)
    if torch.device(device).type != "cpu":
        raise ConfigError(f"device '{device}': use cpu, cuda[:K] or warp-cpu")
    if sim:
        raise ConfigError(f"env.sim {sorted(sim)} applies to the Warp backend only (device cuda or warp-cpu)")
    from mixline.sim.cpu import CpuBackend
    return CpuBackend(model, num_envs, substeps, num_threads or None, **backend_kw)


REGISTRY = {f"coffee/{s}": _make_coffee(s) for s in ("grasp_lift", "insert", "stir", "full")}
REGISTRY.update({f"locomotion/{r}": _make_locomotion(r) for r in ("ant", "humanoid")})


def make_env(name: str, num_envs: int, seed: int = 0, device: str = "cpu", **overrides):
    """A batched env (see `mixline.envs.batched.BatchedEnv`) for a registered task name."""
    if name not in REGISTRY:
        close = difflib.get_close_matches(name, REGISTRY, n=1)
        hint = f"; did you mean '{close[0]}'?" if close else ""
        raise ConfigError(f"unknown task '{name}'{hint} (known: {', '.join(sorted(REGISTRY))})")
    sim = overrides.pop("sim", None)  # backend settings, not task config
    return REGISTRY[name](num_envs, seed, device, overrides, sim)
