"""Wait training: which arms learn when, and the in-episode wait rule.

A schedule is a list of phases, each naming the action groups (arms) that learn. A locked arm either
holds (zero actions, so its joint targets hold) or plays its policy's deterministic action
(`locked: play`, e.g. to take the grasp it learned in an earlier phase); either way its action dims
are masked out of the policy loss and the learner leaves its parameters bit-identical
(`frozen_groups`). A phase advances when the rate at which its learning arms all reach the phase's
`measure` (the task's per-arm flag: "subgoal", e.g. object lifted in hand, or "grasped") over the
last `window` finished episodes reaches `advance_success` (with at least `window` episodes seen in
the phase), or when its `max_iterations` budget is spent; the last phase lasts to the end of
training. `schedule: paper` is the Mixline paper's stage-1 schedule (`paper_phases`).

In-episode rule (`hold`): an arm whose sub-goal holds now (the task's per-arm "subgoal" flag, e.g.
its object lifted in hand) keeps still while another learning arm has not reached its own, so the
first arm to succeed does not wander off while the other catches up. Waiting dims are masked out of
the loss like locked ones (the policy did not choose them).

`end_on_goal`: a phase's episodes end once its learning arms reach its measure (not in the last
phase).

`mode: off` is the ablation: one phase with every arm learning and no in-episode rule.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Literal

import torch

from mixline.config import ConfigError, require


def current_subgoal(info: dict | None) -> torch.Tensor | None:
    """The per-arm sub-goal flags the next action responds to: the step's `info["subgoal"]`, cleared
    for envs that were just reset (their flags belong to the finished episode)."""
    if info is None or info.get("subgoal") is None:
        return None
    return info["subgoal"] & ~info["done"].unsqueeze(-1)


MEASURES = ("subgoal", "grasped")  # per-arm flags a task may report in info (N, groups)


@dataclass(frozen=True)
class WaitPhase:
    name: str
    learn: tuple[str, ...]  # action groups (arms) that act and learn
    advance_success: float = 1.0  # success rate of the learning arms that ends the phase (>1: never)
    max_iterations: int = 0  # budget in iterations; 0 = no budget
    measure: str = "subgoal"  # the per-arm flag the phase's success counts (MEASURES)
    locked: str = "hold"  # the other arms: hold their joint targets, or "play" their frozen policy

    @classmethod
    def from_dict(cls, d: dict) -> WaitPhase:
        unknown = set(d) - {"name", "learn", "advance_success", "max_iterations", "measure", "locked"}
        if unknown:
            raise ConfigError(f"config key 'wait.phases': unknown phase key(s) {sorted(unknown)}")
        if "learn" not in d:
            raise ConfigError(f"config key 'wait.phases': phase {d.get('name', '?')!r} needs 'learn' (arm names)")
        learn = d["learn"]
        learn = (learn,) if isinstance(learn, str) else tuple(learn)
        return cls(str(d.get("name", "+".join(learn))), learn, float(d.get("advance_success", 1.0)),
                   int(d.get("max_iterations", 0)), str(d.get("measure", "subgoal")), str(d.get("locked", "hold")))


def paper_phases(advance_success: float = 0.8, grasp_budget: int = 150) -> tuple[WaitPhase, ...]:
    """The Mixline paper's stage-1 wait training on the coffee arms: the spoon arm learns to grasp
    the spoon while the cup arm holds still; then the cup arm learns to grasp the cup while the spoon
    arm plays its (frozen) policy, taking and keeping the spoon; then both learn the lift. The grasp
    phases advance on the learning arm's grasp (both fingers on its object) or on their budget."""
    return (WaitPhase("spoon_grasp", ("spoon_arm",), advance_success, grasp_budget, "grasped", "hold"),
            WaitPhase("cup_grasp", ("cup_arm",), advance_success, grasp_budget, "grasped", "play"),
            WaitPhase("lift", ("spoon_arm", "cup_arm")))


@dataclass(frozen=True)
class WaitConfig:
    mode: Literal["on", "off"] = "on"
    phases: tuple[WaitPhase, ...] = ()  # empty: one phase, every arm learning
    hold: bool = True  # the in-episode wait rule (needs a task with per-arm sub-goals)
    window: int = 100  # finished episodes the phase success rate is measured over
    schedule: str = ""  # "paper": the paper's stage-1 phases (paper_phases), replacing `phases`
    # the paper schedule's budget per grasp phase, in iterations (150 suits a warm start that already
    # grasps; from a random policy each arm needs its own share of the stage's budget)
    grasp_budget: int = 150
    # a phase's episodes end (truncated, so bootstrapped) at the step after its learning arms all
    # reach its measure: an episode past the phase's goal teaches that phase nothing more, and ending
    # it restarts the env (home or the start bank) sooner. Not in the last phase (task success ends
    # those episodes, env.truncate_on_success)
    end_on_goal: bool = False

    def validate(self) -> None:
        require(self.window >= 1, f"config key 'wait.window' must be >= 1, got {self.window}")
        require(self.grasp_budget >= 1, f"config key 'wait.grasp_budget' must be >= 1, got {self.grasp_budget}")
        require(self.schedule in ("", "paper"), f"config key 'wait.schedule' must be '' or paper, got "
                                                f"{self.schedule!r}")
        for p in self.phases:
            require(len(p.learn) >= 1, f"config key 'wait.phases': phase '{p.name}' learns no arm")
            require(p.max_iterations >= 0, f"config key 'wait.phases': phase '{p.name}' has a negative budget")
            require(p.measure in MEASURES, f"config key 'wait.phases': phase '{p.name}' measure must be one of "
                                           f"{list(MEASURES)}, got {p.measure!r}")
            require(p.locked in ("hold", "play"), f"config key 'wait.phases': phase '{p.name}' locked must be "
                                                  f"hold or play, got {p.locked!r}")

    @property
    def phase_list(self) -> tuple[WaitPhase, ...]:
        return paper_phases(grasp_budget=self.grasp_budget) if self.schedule == "paper" else self.phases


class WaitSchedule:
    """Per-step action masks from the phase and the in-episode rule; tracks phase progress."""

    def __init__(self, cfg: WaitConfig, groups: dict[str, list[int]], action_dim: int,
                 passive: torch.Tensor | None, device):
        self.cfg = cfg
        # A task without action groups (e.g. locomotion) is one group of all its actions: without it
        # no action would be applied or trained.
        groups = groups or {"all": list(range(action_dim))}
        self.groups = groups
        names = list(groups)
        listed = cfg.phase_list
        phases = listed if cfg.mode == "on" and listed else (WaitPhase("all", tuple(names)),)
        for p in phases:
            bad = [g for g in p.learn if g not in groups]
            if bad:
                raise ConfigError(f"config key 'wait.phases': phase '{p.name}' names unknown arm(s) {bad} "
                                  f"(this task has {names})")
        self.phases = phases
        self.hold = cfg.mode == "on" and cfg.hold
        self.device = device
        self.group_cols = torch.zeros((len(names), action_dim), device=device)  # (G, A) 0/1
        for k, g in enumerate(names):
            self.group_cols[k, groups[g]] = 1.0
        self.trainable = 1.0 - (passive.float().to(device) if passive is not None
                                else torch.zeros(action_dim, device=device))
        self.names = names
        self.phase = 0
        self.phase_start = 0  # iteration the phase began
        self.recent: deque[bool] = deque(maxlen=cfg.window)

    # -- masks ------------------------------------------------------------------------------
    @property
    def learning(self) -> torch.Tensor:
        """(G,) bool: groups learning in the current phase."""
        learn = self.phases[self.phase].learn
        return torch.tensor([g in learn for g in self.names], device=self.device)

    @property
    def frozen_groups(self) -> list[int]:
        """Indices of the groups locked in the current phase: the learner must not change them."""
        learn = self.phases[self.phase].learn
        return [k for k, g in enumerate(self.names) if g not in learn]

    @property
    def frozen_columns(self) -> list[list[int]]:
        """The action columns of each locked group."""
        return [self.groups[self.names[k]] for k in self.frozen_groups]

    @property
    def measure(self) -> str:
        return self.phases[self.phase].measure

    def play_mask(self) -> torch.Tensor | None:
        """(A,) 1 where a locked arm plays its deterministic action this phase, or None."""
        if self.phases[self.phase].locked != "play" or not self.frozen_groups:
            return None
        return self.group_cols[self.frozen_groups].sum(0) * self.trainable

    def masks(self, subgoal: torch.Tensor | None, num_envs: int) -> tuple[torch.Tensor, torch.Tensor]:
        """(act, loss) masks (N, A): which action dims are applied, and which are trained on.
        `subgoal` (N, G) bool: per-arm sub-goal reached at the current state, or None."""
        active = self.learning.expand(num_envs, -1)  # (N, G)
        if self.hold and subgoal is not None and len(self.phases[self.phase].learn) > 1:
            waiting_for = active & ~subgoal  # learning arms still working
            others_busy = (waiting_for.sum(1, keepdim=True) - waiting_for.long()) > 0
            active = active & ~(subgoal & others_busy)
        act = active.float() @ self.group_cols  # (N, A)
        return act, act * self.trainable

    def goal_reached(self, info: dict) -> torch.Tensor | None:
        """(N,) envs whose learning arms all hold the phase's measure now (`info[measure]`, the
        envs just reset left out), for `end_on_goal` to end at the next step; None where it does not
        apply (off, the last phase, a task without the flag)."""
        if not self.cfg.end_on_goal or self.phase >= len(self.phases) - 1 or info.get(self.measure) is None:
            return None
        return info[self.measure][:, self.learning].all(1) & ~info["done"]

    # -- phase progress ---------------------------------------------------------------------
    def record(self, reached: torch.Tensor, success: torch.Tensor) -> None:
        """Finished episodes: `reached` (E, G) the phase's measure (`measure`) reached during each,
        `success` (E,) task success. The phase's success: all its learning arms reached it (or, for a
        task without per-arm flags, or the last phase with every arm learning, task success)."""
        learn = self.learning
        ok = success if reached is None or bool(learn.all()) else reached[:, learn].all(1)
        self.recent.extend(bool(x) for x in ok.tolist())

    @property
    def success_rate(self) -> float:
        return sum(self.recent) / len(self.recent) if self.recent else 0.0

    def advance(self, iteration: int) -> bool:
        """Move to the next phase when the current one is done; True if it moved."""
        if self.phase >= len(self.phases) - 1:
            return False
        p = self.phases[self.phase]
        by_rate = len(self.recent) >= self.cfg.window and self.success_rate >= p.advance_success
        by_budget = p.max_iterations > 0 and iteration + 1 - self.phase_start >= p.max_iterations
        if not (by_rate or by_budget):
            return False
        self.phase += 1
        self.phase_start = iteration + 1
        self.recent.clear()
        return True

    @property
    def phase_name(self) -> str:
        return self.phases[self.phase].name

    def state_dict(self) -> dict:
        return {"phase": self.phase, "phase_start": self.phase_start, "recent": list(self.recent)}

    def load_state_dict(self, d: dict) -> None:
        self.phase, self.phase_start = int(d["phase"]), int(d["phase_start"])
        self.recent.clear()
        self.recent.extend(d["recent"])
