"""Collecting whole-task episodes on coffee/full: the scripted expert, the stage policies chained
(stage k+1's policy takes over in the step after stage k's success), or a mix (a fixed share of
the envs driven by the expert, the rest by the chained policies). Every transition is recorded
with the stage reached and the actor that chose it (`SOURCE_IDS`)."""
from __future__ import annotations

import time

import torch

from mixline.data.recorder import Episode, EpisodeRecorder

STAGES = ("grasp_lift", "insert", "stir")
SOURCE_IDS = {"expert": 0, "grasp_lift": 1, "insert": 2, "stir": 3}  # per-step `source` values


def pick(actions: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """(K, N, A) actions of K actors, (N,) actor per env -> (N, A)."""
    return actions.gather(0, index.view(1, -1, 1).expand(1, -1, actions.shape[-1]))[0]


class StageChain:
    """Actors per stage; each env's action comes from the actor of the stage it works on (the
    task's stage progress: 0 grasp_lift, 1 insert, 2 stir, and stir after the end).

    `switch_delay` d > 0: stage k's actor keeps acting for d steps after stage k's success before
    stage k+1's takes over, so the data go past each success threshold before the next behaviour
    starts (a policy that does not observe the stage then has no mixed labels at the threshold)."""

    def __init__(self, env, actors: list, switch_delay: int = 0):
        if len(actors) != len(STAGES):
            raise ValueError(f"need one actor per stage {STAGES}, got {len(actors)}")
        if switch_delay < 0:
            raise ValueError(f"switch_delay must be >= 0, got {switch_delay}")
        self.env, self.actors, self.switch_delay = env, actors, switch_delay
        self._prev = self.stage()
        self._since_up = torch.full_like(self._prev, switch_delay)  # steps since the stage last advanced
        self._acting = self._prev.clone()

    def stage(self) -> torch.Tensor:
        return self.env.task.progress.stage_reached.clamp(max=len(STAGES) - 1)

    def acting_stage(self) -> torch.Tensor:
        """The stage whose actor acts now; call once per env step."""
        stage = self.stage()
        up = stage > self._prev
        self._since_up = torch.where(up, 0, torch.where(stage < self._prev, self.switch_delay, self._since_up + 1))
        self._prev = stage
        self._acting = torch.where(self._since_up < self.switch_delay, (stage - 1).clamp(min=0), stage)
        return self._acting

    def act(self) -> torch.Tensor:
        stage = self.acting_stage()
        return pick(torch.stack([a.act() for a in self.actors]), stage)  # stateless policies: all act

    def source(self) -> torch.Tensor:
        return self._acting + SOURCE_IDS["grasp_lift"]


class VersionMix:
    """Several actors of one stage (versions of its policy); env i acts with version `version[i]`,
    the envs shared out evenly among the versions in an order drawn from `seed` (each stage draws
    its own, so the versions of successive stages combine freely). One version: that actor."""

    def __init__(self, env, actors: list, seed: int):
        if not actors:
            raise ValueError("VersionMix needs at least one actor")
        self.actors = actors
        gen = torch.Generator().manual_seed(seed)
        even = torch.arange(env.num_envs) % len(actors)
        self.version = even[torch.randperm(env.num_envs, generator=gen)].to(env.device)

    def act(self) -> torch.Tensor:
        if len(self.actors) == 1:
            return self.actors[0].act()
        return pick(torch.stack([a.act() for a in self.actors]), self.version)

    def assignment_counts(self) -> list[int]:
        """Envs per version."""
        return torch.bincount(self.version.cpu(), minlength=len(self.actors)).tolist()


class Mixed:
    """The first `num_expert` envs driven by `expert`, the others by `chain`."""

    def __init__(self, env, expert, chain: StageChain, num_expert: int):
        self.expert, self.chain = expert, chain
        self.is_expert = torch.arange(env.num_envs, device=env.device) < num_expert

    def act(self) -> torch.Tensor:
        e = self.expert.act()  # called every step: the expert tracks each env's phase
        return torch.where(self.is_expert[:, None], e, self.chain.act())

    def source(self) -> torch.Tensor:
        return torch.where(self.is_expert, SOURCE_IDS["expert"], self.chain.source())


class ExpertSource:
    def __init__(self, expert):
        self.expert = expert

    def act(self) -> torch.Tensor:
        return self.expert.act()

    def source(self) -> torch.Tensor:
        return torch.zeros(self.expert.env.num_envs, dtype=torch.long)


def collect(env, actor, episodes: int, seed: int, progress=None) -> tuple[list[Episode], dict]:
    """Roll `actor` (`act()` and `source()`) out on `env` until `episodes` episodes ended, spread
    evenly over the envs (env i keeps its first ceil/floor(episodes / N) episodes, so short
    episodes are not over-represented). Returns the episodes and a summary."""
    n = env.num_envs
    quota = torch.full((n,), episodes // n, dtype=torch.long)
    quota[: episodes % n] += 1
    kept = torch.zeros(n, dtype=torch.long)
    rec = EpisodeRecorder(n, env.obs_dim, env.action_dim, env.episode_length, seed)
    rec.start(env.reset(seed))
    out: list[Episode] = []
    t0, steps = time.perf_counter(), 0
    while len(out) < episodes:
        a = actor.act()
        src = actor.source()
        nxt, r, term, trunc, info = env.step(a)
        steps += 1
        for ep in rec.add(a, r, term, trunc, info, nxt, src):
            if kept[ep.env_id] < quota[ep.env_id]:
                kept[ep.env_id] += 1
                out.append(ep)
                if progress is not None:
                    progress(len(out))
    stage = torch.tensor([int(e.stage[-1]) for e in out])
    summary = {"episodes": len(out), "transitions": sum(len(e) for e in out),
               "success_rate": sum(e.success for e in out) / len(out),
               "stage_reached_counts": {str(k): int((stage == k).sum()) for k in range(len(STAGES) + 1)},
               "mean_length": sum(len(e) for e in out) / len(out), "batch_steps": steps,
               "wall_s": round(time.perf_counter() - t0, 2)}
    return out, summary
