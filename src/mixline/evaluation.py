"""Counting episodes of a batched env under any actor (the scripted expert, a trained policy):
success with a Wilson interval, lengths, failures, per-term reward means, and success end states
for the next stage's state bank."""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch


@dataclass
class EpisodeRun:
    """What `run_episodes` measured: one entry per counted episode."""

    task: str
    success: list  # bool per episode
    length: list  # control steps per episode
    stage_reached: list  # int per episode
    failure: list  # name of the failure that ended it, "timeout", or "" (success)
    steps: int  # batch steps taken
    wall_s: float
    success_states: list  # (physics state, joint targets) at the success step, when recorded
    max_arm_arm_force: list = field(default_factory=list)  # N, largest arm-arm contact force in the episode
    max_spoon_cup_force: list = field(default_factory=list)  # N, largest spoon-cup contact force
    returns: list = field(default_factory=list)  # undiscounted return per episode
    term_means: dict = field(default_factory=dict)  # weighted reward term -> mean per env step

    @property
    def episodes(self) -> int:
        return len(self.success)


def wilson_interval(k: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """95% Wilson score interval for k successes in n trials."""
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return (max(0.0, centre - half), min(1.0, centre + half))


class _FinalStates:
    """Records the physics states and joint targets of envs right before the env auto-resets them
    (so an episode that ends at success leaves its success state behind)."""

    def __init__(self, env):
        self.env, self.task = env, env.task
        self._reset = env.task.reset
        self.last: dict[int, tuple] = {}
        env.task.reset = self._hook  # instance attribute: only this env's task is wrapped

    def _hook(self, env_ids, generator):
        ids = torch.as_tensor(env_ids).reshape(-1)
        if len(ids):
            states = self.task.backend.get_state(ids)
            targets = self.task.targets[ids.to(self.task.device)].cpu().numpy()
            self.last = {int(i): (states[k], targets[k]) for k, i in enumerate(ids.tolist())}
        return self._reset(env_ids, generator)

    def close(self):
        self.env.task.reset = self._reset


def run_episodes(env, actor, episodes: int, record_success_states: bool = False,
                 on_step=None, max_steps: int | None = None) -> EpisodeRun:
    """Roll `actor` (anything with `act() -> (N, action_dim)` actions) out until `episodes` episodes
    have ended, spread evenly over the envs (env i counts its first ceil/floor(episodes / N)
    episodes, so short episodes are not over-counted).
    `on_step(step)` is called after the reset (step 0) and after every batch step (video frames)."""
    import time

    n = env.num_envs
    quota = torch.full((n,), episodes // n, dtype=torch.long)
    quota[: episodes % n] += 1
    counted = torch.zeros(n, dtype=torch.long)
    fail_names = None
    out = EpisodeRun(env.name, [], [], [], [], 0, 0.0, [])
    peak = torch.zeros(n, 2, dtype=torch.float64)  # running max of (arm-arm, spoon-cup) force
    rec = _FinalStates(env) if record_success_states else None
    limit = max_steps if max_steps is not None else (int(quota.max()) + 1) * env.episode_length + 10
    term_sums: dict = {}
    t0 = time.perf_counter()
    coffee = hasattr(env.task, "state")
    try:
        env.reset()
        if on_step is not None:
            on_step(0)
        while bool((counted < quota).any()) and out.steps < limit:
            _, _, _, _, info = env.step(actor.act())
            out.steps += 1
            for k, v in info["reward_terms"].items():
                term_sums[k] = term_sums.get(k, 0.0) + v.sum()
            if coffee:  # contact-force peaks of the bimanual scene
                st = env.task.state()
                force = torch.stack([st.arm_arm_force, st.spoon_cup_force], 1).cpu()
                if "episode" in info:  # auto-reset replaced the finished worlds (their last step is not seen)
                    force[info["done"].cpu()] = 0.0
                peak = torch.maximum(peak, force)
            if on_step is not None:
                on_step(out.steps)
            if "episode" not in info:
                continue
            if fail_names is None:
                fail_names = [k for k in info if k.startswith("failure/")]
            ep = info["episode"]
            for k, i in enumerate(ep["env_ids"].tolist()):
                if counted[i] >= quota[i]:
                    continue
                counted[i] += 1
                ok = bool(ep["success"][k])
                out.success.append(ok)
                out.length.append(int(ep["length"][k]))
                out.returns.append(float(ep["return"][k]))
                out.stage_reached.append(int(info["stage_reached"][i]) if "stage_reached" in info else 0)
                why = [f.split("/", 1)[1] for f in fail_names if bool(info[f][i])]
                out.failure.append("" if ok and not why else (why[0] if why else "timeout"))
                out.max_arm_arm_force.append(float(peak[i, 0]))
                out.max_spoon_cup_force.append(float(peak[i, 1]))
                if ok and rec is not None:
                    out.success_states.append(rec.last[i])
            peak[ep["env_ids"].cpu()] = 0.0
    finally:
        if rec is not None:
            rec.close()
    out.wall_s = time.perf_counter() - t0
    out.term_means = {k: float(v) / max(1, out.steps * n) for k, v in term_sums.items()}
    return out


def summarize(run: EpisodeRun, stage: str) -> dict:
    k, n = sum(run.success), run.episodes
    lo, hi = wilson_interval(k, n)
    stages = {"grasp_lift": 1, "insert": 2, "stir": 3}
    names = list(stages) if stage == "full" else [stage] if stage in stages else []  # locomotion: no stages
    reached = torch.tensor(run.stage_reached) if n else torch.zeros(0)
    failures: dict[str, int] = {}
    for f in run.failure:
        if f:
            failures[f] = failures.get(f, 0) + 1
    return {
        "task": run.task, "episodes": n, "successes": k,
        "success_rate": k / n if n else 0.0, "success_ci95": [round(lo, 4), round(hi, 4)],
        "mean_episode_length": float(sum(run.length) / n) if n else 0.0,
        "mean_return": float(sum(run.returns) / n) if n and run.returns else 0.0,
        "reward_term_means": {k: round(v, 5) for k, v in sorted(run.term_means.items())},
        "stage_success": {s: float((reached >= stages[s]).double().mean()) if n else 0.0 for s in names},
        "failures": dict(sorted(failures.items())),
        "max_arm_arm_force_n": round(max(run.max_arm_arm_force or [0.0]), 2),
        "max_spoon_cup_force_n": round(max(run.max_spoon_cup_force or [0.0]), 2),
        "batch_steps": run.steps, "wall_clock_s": round(run.wall_s, 2),
    }


def save_success_bank(env, run: EpisodeRun, path, info: dict | None = None):
    """Write the recorded success states of `run` as a state bank for the next stage."""
    import numpy as np

    from mixline.data.state_bank import StateBank, model_signature
    if not run.success_states:
        from mixline.config import ConfigError
        raise ConfigError(f"no successful {run.task} episodes to save as a state bank")
    states = np.stack([s for s, _ in run.success_states])
    targets = np.stack([t for _, t in run.success_states])
    return StateBank(states, targets, model_signature(env.mj_model), info or {}).save(path)


