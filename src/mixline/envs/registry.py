"""Task names -> env factories, and `make_env`."""
from __future__ import annotations

import difflib

from mixline.config import ConfigError, apply_overrides


def _make_coffee(stage: str):
    def factory(num_envs: int, seed: int, device: str, overrides: dict):
        from mixline.envs.batched import BatchedEnv
        from mixline.sim.scene import PhysicsOptions, build_coffee_model
        from mixline.tasks.coffee import STAGE_DEFAULTS, CoffeeConfig, CoffeeTask

        cfg = apply_overrides(CoffeeConfig(), {**STAGE_DEFAULTS[stage], **overrides}, where="env config")
        model = build_coffee_model(PhysicsOptions(timestep=cfg.control_dt / cfg.substeps))
        backend = _backend(model, num_envs, cfg.substeps, cfg.num_threads, device)
        return BatchedEnv(CoffeeTask(cfg, backend), backend, seed=seed, name=f"coffee/{stage}")
    return factory


def _make_locomotion(robot: str):
    def factory(num_envs: int, seed: int, device: str, overrides: dict):
        from mixline.envs.batched import BatchedEnv
        from mixline.tasks.locomotion import ROBOT_DEFAULTS, LocomotionConfig, LocomotionTask, build_model
        from mixline.tasks.locomotion.task import EXTRA_FIELDS

        cfg = apply_overrides(LocomotionConfig(), {"robot": robot, **ROBOT_DEFAULTS[robot], **overrides},
                              where="env config")
        backend = _backend(build_model(robot), num_envs, cfg.frame_skip, cfg.num_threads, device,
                           extra=EXTRA_FIELDS[robot], post_step="rne")
        return BatchedEnv(LocomotionTask(cfg, backend), backend, seed=seed, name=f"locomotion/{robot}")
    return factory


def _backend(model, num_envs: int, substeps: int, num_threads: int, device: str, **backend_kw):
    import torch

    if not isinstance(num_envs, int) or isinstance(num_envs, bool) or num_envs <= 0:
        raise ConfigError(f"num_envs must be a positive integer, got {num_envs!r}")
    dev = torch.device(device)
    if dev.type != "cpu":
        raise ConfigError(f"device '{device}': only the CPU backend is available in this build "
                          "(the MuJoCo Warp GPU backend is not implemented yet)")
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
    return REGISTRY[name](num_envs, seed, device, overrides)
