"""The coffee stages' reward tables and the reward they make: each term of `rewards.py` declared
once, one line per term in a per-stage table (`STAGE_TERMS`, `COMMON_TERMS`: name, function, default
weight, value range, the config keys it reads), and `stage_rewards`, which picks each env's terms by
the stage it works on, weights and sums them, splits them by arm on request (each arm's own terms
plus half of each scene term: per-arm credit for PPO) and, in the full task, adds a stage offset so
that any state of a later stage pays more per step than any state of an earlier one."""
from __future__ import annotations

import functools
import math
from collections.abc import Callable
from typing import NamedTuple

import torch

from mixline.tasks.coffee.rewards import (
    CUP_SPEED_CLIP,
    FORCE_EXCESS_CLIP,
    STIR_SPEED_CLIP,
    action,
    arm_clearance,
    around_term,
    collision,
    cup_still,
    cup_tilt,
    cup_upright,
    distance,
    fall,
    finger,
    grasp_pose,
    held,
    insert_align,
    insert_approach,
    insert_depth,
    insert_xy,
    lift,
    reach,
    rotation,
    stir_force,
    stir_inside,
    stir_progress,
    stir_streak,
)
from mixline.tasks.coffee.state import CoffeeState


class RewTerm(NamedTuple):
    """One reward or penalty term: its function, default weight (env config key `w_<name>`
    overrides it), the range of its unweighted value summed over the arms (bounds the stage
    offsets; checked by the tests), and the config keys it reads."""
    name: str
    fn: Callable
    weight: float
    range: tuple[float, float]
    params: tuple[str, ...] = ()


# Terms shared by two stages are one object, listed in both.
HELD = RewTerm("held", held, 1.0, (0, 2))
INSERT_DEPTH = RewTerm("insert_depth", insert_depth, 4.0, (0, 1),
                       ("insert_entry_height", "insert_target_depth", "upright_deg"))
CUP_UPRIGHT = RewTerm("cup_upright", cup_upright, 1.0, (0, 1))
# Stages 2 and 3 bring the arms' wrists together over the cup: insert's success needs them
# insert_clearance apart, and this slope leads there before the collision term's 50 N.
ARM_CLEARANCE = RewTerm("arm_clearance", arm_clearance, -2.0, (0, 1), ("clearance_margin",))

STAGE_TERMS: tuple[tuple[RewTerm, ...], ...] = (
    (  # stage 1, grasp_lift (the reference's weights, lift re-scaled; reach added)
        RewTerm("distance", distance, 2.0, (0, 6)),
        RewTerm("reach", reach, 2.0, (0, 2), ("reach_scale", "reach_lever")),
        RewTerm("rotation", rotation, 0.5, (-2, 2)),
        RewTerm("around", around_term, 0.25, (0, 3)),
        # off by default (the reference reward); the cpu PPO preset turns it on
        RewTerm("grasp_pose", grasp_pose, 0.0, (0, 2), ("grasp_pose_scale", "grasp_pose_lever")),
        RewTerm("finger", finger, 5.0, (0, 2)),
        RewTerm("lift", lift, 4.0, (0, 2), ("lift_height",)),
    ),
    (  # stage 2, insert
        HELD,
        RewTerm("insert_approach", insert_approach, 4.0, (0, 1), ("insert_entry_height", "insert_approach_scale")),
        RewTerm("insert_xy", insert_xy, 3.0, (0, 1)),
        RewTerm("insert_align", insert_align, 1.0, (0, 1)),
        INSERT_DEPTH,
        CUP_UPRIGHT,
        ARM_CLEARANCE,
    ),
    (  # stage 3, stir. insert_depth again: stir_inside alone is a step with no slope back, and PPO
        # pulled the spoon out of the cup within the first 100 iterations (notebook 2026-12-17)
        HELD,
        INSERT_DEPTH,
        RewTerm("stir_inside", stir_inside, 2.0, (0, 1), ("insert_depth", "upright_deg")),
        # 20 left PPO holding the spoon still in the cup (docs/notebook/2026-12-17-and-before.md)
        RewTerm("stir_progress", stir_progress, 60.0, (-STIR_SPEED_CLIP, STIR_SPEED_CLIP), ("control_dt",)),
        RewTerm("stir_streak", stir_streak, 4.0, (0, 1), ("stir_turns",)),
        RewTerm("stir_force", stir_force, -1.0, (0, FORCE_EXCESS_CLIP), ("stir_max_force",)),
        RewTerm("cup_still", cup_still, -5.0, (0, CUP_SPEED_CLIP)),
        CUP_UPRIGHT,
        ARM_CLEARANCE,
    ),
)
COMMON_TERMS: tuple[RewTerm, ...] = (  # every stage
    RewTerm("action", action, -0.01, (0, 18)),
    RewTerm("collision", collision, -1.0, (0, 5), ("collision_force",)),
    RewTerm("fall", fall, -10.0, (0, 1), ("fall_margin",)),
    RewTerm("cup_tilt", cup_tilt, -2.0, (0, math.pi), ("upright_deg",)),
)
TERMS: dict[str, RewTerm] = {t.name: t for table in (*STAGE_TERMS, COMMON_TERMS) for t in table}


def weight(cfg, name: str) -> float:
    return getattr(cfg, f"w_{name}")


def _bounds(cfg, terms: tuple[RewTerm, ...]) -> tuple[float, float]:
    """Least and greatest weighted sum of `terms` over their ranges."""
    lo = hi = 0.0
    for t in terms:
        w, (t_lo, t_hi) = weight(cfg, t.name), t.range
        lo, hi = lo + min(w * t_lo, w * t_hi), hi + max(w * t_lo, w * t_hi)
    return lo, hi


def _cached_constant(fn):
    """`fn` memoized outside torch.compile. Inside it, dynamo traces `fn` itself and bakes its result
    in as a constant; called through an lru_cache it would warn about the cache on every run."""
    cached = functools.lru_cache(maxsize=64)(fn)

    @functools.wraps(fn)
    def get(*args):
        return fn(*args) if torch.compiler.is_compiling() else cached(*args)
    return get


@_cached_constant
def stage_offsets(cfg) -> tuple[float, ...]:
    """Per-step offset of stages 0..3 (3 = all done) in the full task: each stage starts where the
    previous one's best ends, plus stage_bonus, so the worst state of stage k+1 out-pays the best of
    stage k (penalties common to all stages excluded: they are equal on both sides)."""
    bounds = [_bounds(cfg, terms) for terms in STAGE_TERMS] + [(0.0, 0.0)]
    off = [0.0]
    for k in range(3):
        off.append(off[k] + bounds[k][1] - bounds[k + 1][0] + cfg.stage_bonus)
    return tuple(off)


@_cached_constant
def _offsets_tensor(cfg, device) -> torch.Tensor:
    return torch.tensor(stage_offsets(cfg), dtype=torch.float64, device=device)


class StageRewards(NamedTuple):
    terms: dict[str, torch.Tensor]  # weighted term -> (N,) float64, summed over the arms
    per_arm: torch.Tensor | None  # (N, 2) float64 reward of each arm (with split_arms), sums to the total
    total: torch.Tensor  # (N,) float64, the sum of the terms


@_cached_constant
def _weights(cfg, names: tuple[str, ...], device) -> torch.Tensor:
    return torch.tensor([weight(cfg, n) for n in names], dtype=torch.float64, device=device)


def _weighted_block(cfg, part: list, mask: torch.Tensor | None, device) -> torch.Tensor:
    """The unweighted terms `part` [(name, (N,) or (N, 2))] stacked on a last axis and weighted,
    zeroed where `mask` is false."""
    w = _weights(cfg, tuple(n for n, _ in part), device)
    if mask is not None:
        w = w * mask.view(-1, *[1] * part[0][1].dim())
    return torch.stack([v for _, v in part], dim=-1) * w


def stage_rewards(st: CoffeeState, cfg, stage: torch.Tensor, ctx: dict | None = None,
                  stages=(0, 1, 2), offset: bool = False, split_arms: bool = False) -> StageRewards:
    """Weighted terms of the stage each env works on (`stage` (N,) long, 0..2, 3 = done), zero
    elsewhere, plus the common penalties; with `offset`, the "stage_offset" term of the full task.
    `stages`: the stages whose terms are computed (a stage task needs only its own). `split_arms`:
    also each arm's reward: its own terms plus half of each scene term.

    The terms are stacked and weighted in a few batched ops (a handful of small torch ops per term
    cost more than the physics they score, docs/notebook/2026-12-17-and-before.md)."""
    ctx = ctx or {}
    multi = len(stages) > 1  # a stage task works on one stage only: no mask
    groups = [(STAGE_TERMS[k], stage == k if multi else None) for k in stages] + [(COMMON_TERMS, None)]
    arm_names, arm_blocks, scene_names, scene_blocks = [], [], [], []
    for table, mask in groups:
        arm, scene_ = [], []
        for t in table:
            if weight(cfg, t.name) == 0:  # switched off: not computed, not reported
                continue
            v = t.fn(st, cfg, ctx)
            (arm if v.dim() == 2 else scene_).append((t.name, v))
        for part, out_names, blocks in ((arm, arm_names, arm_blocks), (scene_, scene_names, scene_blocks)):
            if part:
                blocks.append(_weighted_block(cfg, part, mask, stage.device))
                out_names.extend(n for n, _ in part)
    if offset:
        scene_blocks.append(_offsets_tensor(cfg, stage.device)[stage.clamp(0, 3)][:, None])
        scene_names.append("stage_offset")
    n = stage.shape[0]
    arms = torch.cat(arm_blocks, -1) if arm_blocks else st.actions.new_zeros((n, 2, 0), dtype=torch.float64)
    scene_ = torch.cat(scene_blocks, -1) if scene_blocks else arms.new_zeros((n, 0))
    flat = torch.cat([arms.sum(1), scene_], 1)  # (N, K) each term summed over the arms
    terms: dict[str, torch.Tensor] = {}
    for name, col in zip(arm_names + scene_names, flat.unbind(1)):
        terms[name] = terms[name] + col if name in terms else col  # a term of two stages: one entry
    per_arm = arms.sum(-1) + 0.5 * scene_.sum(-1, keepdim=True) if split_arms else None
    return StageRewards(terms, per_arm, flat.sum(1))
