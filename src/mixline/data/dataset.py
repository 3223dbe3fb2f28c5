"""Offline datasets as Minari datasets (HDF5), and their D4RL-style flat view.

A dataset directory `D` has Minari's layout (`D/data/main_data.hdf5`, `D/data/metadata.json`):
`minari.MinariDataset(D / "data")` opens it, and `minari.load_dataset(dataset_id)` does when
`MINARI_DATASETS_PATH` is the folder `D` lies in under its id (what `mixline collect` writes:
`<root>/<dataset_id>`). Per-step infos: `stage` (stage reached after the step), `source` (which
actor chose the action), `success`. Dataset metadata (`mixline/*` keys, JSON strings): the task,
its env config, seeds, the sources, and free-form provenance.

Writing goes to a temporary sibling folder that is renamed into place, so a crash never leaves a
half-written dataset under the final name.
"""
from __future__ import annotations

import dataclasses
import json
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from mixline.config import ConfigError
from mixline.data.recorder import Episode

META_PREFIX = "mixline/"


def _spaces(obs_dim: int, action_dim: int):
    from gymnasium import spaces
    return (spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32), spaces.Box(-1.0, 1.0, (action_dim,), np.float32))


def _env_spec(task: str, env_config: dict):
    """The Gymnasium spec of `task` with its config as kwargs (Minari stores it; recover_environment rebuilds it)."""
    import gymnasium as gym

    from mixline.envs.gym import GYM_IDS
    ids = {v: k for k, v in GYM_IDS.items()}
    if task not in ids:
        return None
    spec = gym.spec(ids[task])
    kwargs = {k: v for k, v in env_config.items() if k not in ("num_threads",)}
    return dataclasses.replace(spec, kwargs={**spec.kwargs, **kwargs})  # the spec's own kwargs name the task


def write_dataset(path, dataset_id: str, episodes: list[Episode], task: str, env_config: dict,
                  obs_dim: int, action_dim: int, sources: list[str], meta: dict | None = None,
                  overwrite: bool = False) -> Path:
    """Write `episodes` as the Minari dataset `dataset_id` into the directory `path`."""
    import minari
    from minari.data_collector.episode_buffer import EpisodeBuffer

    path = Path(path)
    if not episodes:
        raise ValueError("no episodes to write")
    if path.exists() and not overwrite:
        raise ConfigError(f"dataset folder {path} already exists (pass overwrite / --overwrite)")
    buffers = [EpisodeBuffer(id=k, seed=e.seed, observations=e.observations, actions=e.actions,
                             rewards=e.rewards.astype(np.float64), terminations=e.terminations,
                             truncations=e.truncations,
                             infos={"stage": e.stage, "source": e.source,
                                    "success": np.full(len(e), e.success)})
               for k, e in enumerate(episodes)]
    obs_space, act_space = _spaces(obs_dim, action_dim)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp_root = Path(tempfile.mkdtemp(prefix=f".{path.name}.", dir=path.parent)).resolve()  # Minari needs it absolute
    old_env = os.environ.get("MINARI_DATASETS_PATH")
    try:
        os.environ["MINARI_DATASETS_PATH"] = str(tmp_root)
        import warnings
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # author/permalink/eval_env reminders
            ds = minari.create_dataset_from_buffers(
                dataset_id, buffers, env=_env_spec(task, env_config), action_space=act_space,
                observation_space=obs_space, algorithm_name="+".join(sources), author="mixline",
                code_permalink="https://github.com/mixline/mixline", data_format="hdf5",
                description=f"{task}: {len(episodes)} episodes from {', '.join(sources)}")
        ds.storage.update_metadata({
            f"{META_PREFIX}task": task, f"{META_PREFIX}env_config": json.dumps(env_config, sort_keys=True),
            f"{META_PREFIX}sources": json.dumps(sources),
            f"{META_PREFIX}seeds": json.dumps(sorted({int(e.seed) for e in episodes})),
            f"{META_PREFIX}meta": json.dumps(meta or {}, sort_keys=True, default=str)})
        built = tmp_root / dataset_id
        for f in (built / "data").iterdir():
            with open(f, "rb+") as fh:
                os.fsync(fh.fileno())
        trash = None
        if path.exists():
            trash = path.with_name(f".{path.name}.old-{os.getpid()}")
            os.replace(path, trash)
        os.replace(built, path)
        if trash is not None:
            shutil.rmtree(trash, ignore_errors=True)
    finally:
        if old_env is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = old_env
        shutil.rmtree(tmp_root, ignore_errors=True)
    return path


def open_dataset(path):
    """The `minari.MinariDataset` at directory `path`, with clear errors for missing or damaged files."""
    import minari
    path = Path(path)
    data = path / "data" if (path / "data").is_dir() else path
    main = data / "main_data.hdf5"
    if not main.is_file() or not (data / "metadata.json").is_file():
        raise ConfigError(f"no dataset at {path} (expected {main} and metadata.json)")
    try:
        return minari.MinariDataset(data)
    except Exception as e:  # h5py / json errors of a truncated or foreign file
        raise ConfigError(f"dataset {path} cannot be read (truncated or corrupt): {type(e).__name__}: {e}") from None


def dataset_meta(ds) -> dict:
    """The mixline metadata of an open dataset (decoded)."""
    m = ds.storage.metadata
    out = {}
    for k, v in m.items():
        if k.startswith(META_PREFIX):
            name = k[len(META_PREFIX):]
            out[name] = v if name == "task" else json.loads(v)
    return out


def load_flat(path, obs_dim: int | None = None, action_dim: int | None = None) -> dict[str, np.ndarray]:
    """D4RL-style transitions of the whole dataset: observations, actions, rewards,
    next_observations, terminals, timeouts, plus stage, source, success and episode (index of the
    episode of each transition). next_observations[i] is the observation actions[i] led to."""
    ds = open_dataset(path)
    space_obs, space_act = ds.observation_space.shape, ds.action_space.shape
    if obs_dim is not None and space_obs != (obs_dim,):
        raise ConfigError(f"dataset {path} has observations of shape {space_obs}, expected ({obs_dim},)")
    if action_dim is not None and space_act != (action_dim,):
        raise ConfigError(f"dataset {path} has actions of shape {space_act}, expected ({action_dim},)")
    parts: dict[str, list] = {k: [] for k in ("observations", "actions", "rewards", "next_observations", "terminals",
                                              "timeouts", "stage", "source", "success", "episode")}
    try:
        for k, ep in enumerate(ds.iterate_episodes()):
            L = len(ep.actions)
            if ep.observations.shape != (L + 1, *space_obs):
                raise ConfigError(f"dataset {path}: episode {ep.id} has {ep.observations.shape[0]} observations "
                                  f"for {L} actions (expected {L + 1})")
            parts["observations"].append(ep.observations[:-1])
            parts["next_observations"].append(ep.observations[1:])
            parts["actions"].append(ep.actions)
            parts["rewards"].append(ep.rewards)
            parts["terminals"].append(ep.terminations)
            parts["timeouts"].append(ep.truncations)
            for name in ("stage", "source", "success"):
                parts[name].append(ep.infos[name][:L])
            parts["episode"].append(np.full(L, k))
    except ConfigError:
        raise
    except Exception as e:
        raise ConfigError(f"dataset {path} cannot be read (truncated or corrupt): {type(e).__name__}: {e}") from None
    out = {k: np.concatenate(v) for k, v in parts.items()}
    for k in ("observations", "next_observations", "actions", "rewards"):
        out[k] = out[k].astype(np.float32)
    for k in ("terminals", "timeouts", "success"):
        out[k] = out[k].astype(bool)
    return out
