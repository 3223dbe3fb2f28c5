"""Start-state banks built by the scripted expert: end states of a stage (the next stage's reset
distribution) and states along a stage's own expert episodes (some of its training episodes start
there, `env.state_bank_fraction`)."""
from __future__ import annotations

import torch

from mixline.control.expert import CoffeeExpert, ExpertConfig
from mixline.evaluation import run_episodes, save_success_bank, summarize

PREVIOUS_STAGE = {"insert": "grasp_lift", "stir": "insert"}
NEAR_GRASP = 0.06  # m, TCP to grasp site: the final approach (the reference's distance kernel doubles inside it)


def in_final_approach(st) -> torch.Tensor:
    """(N, 2 arms): the arm's TCP within NEAR_GRASP of its grasp site, its object not yet held."""
    return (st.grip_distance < NEAR_GRASP) & ~st.held


def build_bank(stage: str, path, episodes: int, num_envs: int, seed: int, log=None,
               cfg: ExpertConfig = ExpertConfig(), **env_kw) -> dict:
    """A state bank of successful end states of `stage` (grasp_lift or insert; insert starts from a
    grasp_lift bank built first), from `episodes` expert episodes. Returns the runs' summaries."""
    from pathlib import Path

    from mixline.envs.registry import make_env
    summaries = {}
    bank = ""
    if stage in PREVIOUS_STAGE:
        prev = Path(str(path) + f".{PREVIOUS_STAGE[stage]}.npz")
        summaries.update(build_bank(PREVIOUS_STAGE[stage], prev, episodes, num_envs, seed + 1, log, cfg, **env_kw))
        bank = str(prev)
    env = make_env(f"coffee/{stage}", num_envs=num_envs, seed=seed, terminate_on_success=True,
                   state_bank=bank, **env_kw)
    try:
        run = run_episodes(env, CoffeeExpert(env, cfg), episodes, record_success_states=True)
        summaries[stage] = summarize(run, stage)
        if log:
            log(f"bank {stage}: {sum(run.success)}/{run.episodes} successful end states -> {path}")
        save_success_bank(env, run, path, {"source": f"mixline expert coffee/{stage}", "seed": seed,
                                           "episodes": run.episodes})
    finally:
        env.close()
    return summaries


def build_trajectory_bank(stage: str, path, episodes: int, num_envs: int, seed: int, every: int = 4,
                          near_every: int | None = None, log=None, cfg: ExpertConfig = ExpertConfig(),
                          **env_kw) -> dict:
    """A state bank of states *along* successful expert episodes of `stage` (every `every`-th
    control step after the first), to start some training episodes of that same stage from
    (`env.state_bank_fraction`): PPO then meets the states near a grasp early instead of having to
    find them from the home pose. `near_every` (< every) keeps the final approach denser: the steps
    where an arm's TCP is within NEAR_GRASP of its grasp site and its object not yet held (the
    expert passes them quickly and then holds for most of the episode: with every 4th step, 1.3% of
    the bank had the cup arm within 2 cm and not yet holding). Returns the run's summary."""
    import numpy as np

    from mixline.data.state_bank import StateBank, model_signature
    from mixline.envs.registry import make_env
    if every < 1 or (near_every is not None and near_every < 1):
        raise ValueError(f"every and near_every must be >= 1, got {every} and {near_every}")
    env = make_env(f"coffee/{stage}", num_envs=num_envs, seed=seed, terminate_on_success=True, **env_kw)
    n, all_ids = env.num_envs, torch.arange(env.num_envs)
    episode = torch.zeros(n, dtype=torch.long)  # per env: the index of its running episode
    snaps = []  # (episode index per env, mid-episode mask, states, targets)
    succeeded = set()  # (env, episode) pairs that ended in success

    def on_step(step: int) -> None:
        info = env.last_info
        if info is not None and "episode" in info:
            ep = info["episode"]
            for i, ok in zip(ep["env_ids"].tolist(), ep["success"].tolist()):
                if ok:
                    succeeded.add((i, int(episode[i])))
            episode[ep["env_ids"].cpu()] += 1
        if step == 0:
            return
        keep = torch.full((n,), step % every == 0)
        if near_every is not None and step % near_every == 0:
            keep |= in_final_approach(env.task.state()).any(1).cpu()
        keep &= env.episode_step.cpu() > 0  # a world reset this step is at its home pose
        if bool(keep.any()):
            snaps.append((episode.clone(), keep, env.backend.get_state(all_ids), env.task.targets.cpu().numpy().copy()))

    try:
        run = run_episodes(env, CoffeeExpert(env, cfg), episodes, on_step=on_step)
        keep_s, keep_t = [], []
        for ep_idx, keep, states, targets in snaps:
            rows = [i for i in range(n) if keep[i] and (i, int(ep_idx[i])) in succeeded]
            keep_s.append(states[rows])
            keep_t.append(targets[rows])
        states, targets = np.concatenate(keep_s), np.concatenate(keep_t)
        if not len(states):
            from mixline.config import ConfigError
            raise ConfigError(f"no successful expert coffee/{stage} episodes to take start states from")
        StateBank(states, targets, model_signature(env.mj_model),
                  {"source": f"mixline expert coffee/{stage}, states along successful episodes every {every} steps"
                             + (f", every {near_every} within {NEAR_GRASP} m of a grasp" if near_every else ""),
                   "seed": seed, "episodes": run.episodes}).save(path)
        if log:
            log(f"trajectory bank {stage}: {len(states)} states from {sum(run.success)}/{run.episodes} "
                f"successful expert episodes -> {path}")
        return summarize(run, stage)
    finally:
        env.close()
