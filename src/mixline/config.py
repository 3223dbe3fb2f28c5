"""Dataclass configs with validated overrides (`--set key=value`, `make_env(**overrides)`)."""
from __future__ import annotations

import dataclasses
import difflib
import typing
from pathlib import Path


class ConfigError(ValueError):
    """A user-facing configuration mistake; the CLI prints it on one line without a traceback."""


def preset_dir(kind: str) -> Path:
    """The folder of the shipped presets of `kind` (train, offline, run): package data of mixline,
    found wherever the package is installed (a wheel, an editable checkout)."""
    from importlib.resources import files
    return Path(str(files("mixline").joinpath("configs", kind)))


def _coerce(name: str, value, typ):
    origin = typing.get_origin(typ)
    if origin is typing.Literal:
        if value not in typing.get_args(typ):
            raise ConfigError(f"config key '{name}': {value!r} is not one of {list(typing.get_args(typ))}")
        return value
    if typ is bool:
        if isinstance(value, str):
            low = value.lower()
            if low in ("1", "true", "yes", "on"):
                return True
            if low in ("0", "false", "no", "off"):
                return False
        if isinstance(value, bool):
            return value
        raise ConfigError(f"config key '{name}': expected a boolean, got {value!r}")
    if typ in (int, float, str):
        if typ is int and isinstance(value, float) and not value.is_integer():
            raise ConfigError(f"config key '{name}': expected an integer, got {value!r}")
        if typ in (int, float) and isinstance(value, bool):
            raise ConfigError(f"config key '{name}': expected a number, got {value!r}")
        try:
            return typ(value) if typ is not int else int(float(value)) if isinstance(value, str) else int(value)
        except (TypeError, ValueError):
            raise ConfigError(f"config key '{name}': expected {typ.__name__}, got {value!r}") from None
    return value


def apply_overrides(cfg, overrides: dict, where: str = "config"):
    """A copy of dataclass `cfg` with `overrides` applied; unknown keys name the closest match."""
    fields = {f.name: f for f in dataclasses.fields(cfg)}
    hints = typing.get_type_hints(type(cfg))
    changes = {}
    for key, value in overrides.items():
        if key not in fields:
            close = difflib.get_close_matches(key, fields, n=1)
            hint = f"; did you mean '{close[0]}'?" if close else ""
            raise ConfigError(f"unknown {where} key '{key}'{hint}")
        changes[key] = _coerce(key, value, hints[key])
    new = dataclasses.replace(cfg, **changes)
    check = getattr(new, "validate", None)
    if check is not None:
        check()
    return new


def require(cond: bool, message: str) -> None:
    if not cond:
        raise ConfigError(message)
