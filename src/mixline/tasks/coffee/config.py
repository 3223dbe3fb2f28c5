"""Configuration of the coffee-stirring tasks (every key overridable via make_env / --set)."""
from __future__ import annotations

import math
from dataclasses import dataclass, field, make_dataclass
from typing import Literal

from mixline.config import require
from mixline.tasks.coffee.reward_table import TERMS

# One config key w_<term> per reward term, its default the weight in the term's table line.
RewardWeights = make_dataclass("RewardWeights", [(f"w_{name}", float, field(default=t.weight))
                                                 for name, t in TERMS.items()], frozen=True)

Stage = Literal["grasp_lift", "insert", "stir", "full"]


@dataclass(frozen=True)
class CoffeeConfig(RewardWeights):
    stage: Stage = "grasp_lift"
    episode_length: int = 500  # control steps (60 Hz): ~8.3 s
    control_dt: float = 1.0 / 60.0
    substeps: int = 4  # physics steps per control step: 240 Hz physics
    # Relative joint-target control (reference): target += speed_scale * dt * action * action_scale.
    action_scale: float = 7.5
    arm_speed_scale: float = 1.0
    finger_speed_scale: float = 0.1
    joint_noise: float = 0.05  # uniform reset noise on the default arm pose, rad
    obs_clip: float = 5.0
    num_threads: int = 0  # physics threads; 0 = all cores available to the process
    # "learned": the policy's finger actions drive the fingers; "auto": as in the reference, the
    # fingers close when the around test holds (pads on both sides of the object), else open.
    gripper: Literal["learned", "auto"] = "learned"
    auto_hold: bool = False  # auto mode: a closed gripper stays closed while its object is in hand
    # In hand: touched by both fingers, or its grasp site within this of the TCP (a hand jerked
    # by exploration loses finger contact for a step without losing the object).
    hold_radius: float = 0.02
    # Also report each arm's share of the reward, info["group_reward"] (N, 2): its own terms plus half
    # of the scene's (PPO's per-arm credit, ppo.credit: per_arm). Sums to the reward.
    group_rewards: bool = False
    # Full task: append the stage worked on (one-hot grasp_lift, insert, stir; stir after the end) to the
    # observation, 77 entries. The stage follows from the success history, which a policy of the 74
    # entries cannot see: near a stage's success threshold its states look like the next stage's start.
    observe_stage: bool = False
    # torch.compile the per-step scoring (evaluate) and the observation: one graph of single-threaded
    # kernels instead of ~250 small torch ops (docs/physics.md). Costs 8-50 s of compilation at the
    # first step; results equal the eager ones (bit-identical in tests/test_env_api.py).
    compiled: bool = False
    state_bank: str = ""  # .npz of saved full physics states to reset from (instead of the home pose)
    # Share of resets drawn from state_bank; the others start at the home pose. Below 1: a stage trained
    # partly from states along expert episodes of itself (`mixline train --bank-from expert` on
    # grasp_lift); such episodes are left out of the training success rates (info["bank_start"]).
    state_bank_fraction: float = 1.0
    # Stage-1 success: both objects held by both fingers of their gripper and lifted this high
    # above their rest height, for this many consecutive control steps.
    lift_height: float = 0.10
    success_hold_steps: int = 10
    terminate_on_success: bool = False
    # End at success as a truncation instead: learners bootstrap from the success state as if the
    # episode went on (PPO training), so success is not cut short of its future reward, and the
    # policy need not learn to hold the object still for the rest of a long episode.
    truncate_on_success: bool = False
    # Stage 2: tip at least this far below the rim, inside the cup, cup tilted less than upright_deg.
    insert_depth: float = 0.01
    upright_deg: float = 20.0
    # ... and the arms this far apart (m, surface to surface of their wrist capsules): stir starts
    # from insert's success states, and from arms a few mm apart (recipe seed 2's insert policy) any
    # exploring stir pressed them together (docs/notebook/2026-12-18.md).
    insert_clearance: float = 0.02
    # Stage 3: turns swept by the tip about the cup axis, with spoon-cup contact force below this (N).
    stir_turns: float = 1.0
    stir_max_force: float = 5.0
    # Failures (terminations, not time-outs).
    fall_margin: float = 0.05  # an object this far below its rest height has been dropped
    cup_fail_tilt_deg: float = 60.0  # cup tipped over
    max_object_height: float = 1.0  # an object this high above the table has been ejected
    # Unsafe arm pose: elbow (joint 4) within this of straight, its singular configuration, or a
    # fingertip centre point below the table top.
    elbow_singularity_margin: float = 0.05
    drop_grace_steps: int = 10  # insert/stir: an object out of hand (hold_radius) this long has been dropped
    # Rewards: reward = sum of w_<term> * term over the stage's terms. The weights w_<term> are
    # config keys declared by the term tables of reward_table.py (RewardWeights); any finite number is
    # accepted (0 switches a term off, a flipped sign inverts it). Term parameters:
    collision_force: float = 50.0  # N: an arm contact above this counts as a collision
    insert_target_depth: float = 0.04  # m below the rim where insert_depth saturates
    stage_bonus: float = 1.0  # full task: margin by which a later stage out-pays an earlier one, per step
    reach_scale: float = 0.1  # m: length scale of the reach term's tanh kernel
    reach_lever: float = 0.0  # m per rad: angle errors added to the reach distance (0 = distance only)
    grasp_pose_scale: float = 0.02  # m: length scale of the grasp_pose term (distance + lever x angles)
    grasp_pose_lever: float = 0.05  # m per rad: how much an angle error counts against the distance
    insert_approach_scale: float = 0.3  # m: tanh length scale of insert_approach
    insert_entry_height: float = 0.03  # m above the rim, on the cup axis: where insert_approach aims the tip
    clearance_margin: float = 0.04  # m: arm_clearance penalises arms closer than this, linearly

    def validate(self) -> None:
        require(not (self.terminate_on_success and self.truncate_on_success),
                "config keys 'terminate_on_success' and 'truncate_on_success' exclude each other")
        require(not self.observe_stage or self.stage == "full",
                f"config key 'observe_stage' is for stage 'full' (a stage task's stage is fixed), "
                f"got stage {self.stage!r}")
        require(self.episode_length > 0, f"config key 'episode_length' must be > 0, got {self.episode_length}")
        require(self.control_dt > 0, f"config key 'control_dt' must be > 0, got {self.control_dt}")
        require(self.substeps > 0, f"config key 'substeps' must be > 0, got {self.substeps}")
        require(self.action_scale > 0, f"config key 'action_scale' must be > 0, got {self.action_scale}")
        require(0 <= self.state_bank_fraction <= 1,
                f"config key 'state_bank_fraction' must be in [0, 1], got {self.state_bank_fraction}")
        require(self.joint_noise >= 0, f"config key 'joint_noise' must be >= 0, got {self.joint_noise}")
        require(self.obs_clip > 0, f"config key 'obs_clip' must be > 0, got {self.obs_clip}")
        require(self.num_threads >= 0, f"config key 'num_threads' must be >= 0, got {self.num_threads}")
        require(self.lift_height > 0, f"config key 'lift_height' must be > 0, got {self.lift_height}")
        require(self.success_hold_steps >= 1,
                f"config key 'success_hold_steps' must be >= 1, got {self.success_hold_steps}")
        require(self.fall_margin > 0, f"config key 'fall_margin' must be > 0, got {self.fall_margin}")
        require(self.collision_force >= 0, f"config key 'collision_force' must be >= 0, got {self.collision_force}")
        require(self.insert_target_depth > 0,
                f"config key 'insert_target_depth' must be > 0, got {self.insert_target_depth}")
        require(self.stage_bonus >= 0, f"config key 'stage_bonus' must be >= 0, got {self.stage_bonus}")
        require(self.insert_approach_scale > 0,
                f"config key 'insert_approach_scale' must be > 0, got {self.insert_approach_scale}")
        require(self.reach_scale > 0, f"config key 'reach_scale' must be > 0, got {self.reach_scale}")
        require(self.grasp_pose_scale > 0, f"config key 'grasp_pose_scale' must be > 0, got {self.grasp_pose_scale}")
        require(self.reach_lever >= 0, f"config key 'reach_lever' must be >= 0, got {self.reach_lever}")
        require(self.grasp_pose_lever >= 0, f"config key 'grasp_pose_lever' must be >= 0, got {self.grasp_pose_lever}")
        require(self.insert_clearance >= 0, f"config key 'insert_clearance' must be >= 0, got {self.insert_clearance}")
        require(self.clearance_margin > 0, f"config key 'clearance_margin' must be > 0, got {self.clearance_margin}")
        require(self.stir_max_force > 0, f"config key 'stir_max_force' must be > 0, got {self.stir_max_force}")
        for key in self.__dataclass_fields__:
            if key.startswith("w_"):
                w = getattr(self, key)
                ok = isinstance(w, (int, float)) and not isinstance(w, bool) and math.isfinite(w)
                require(ok, f"config key '{key}' must be a finite number, got {w!r}")
        require(0 < self.cup_fail_tilt_deg <= 180,
                f"config key 'cup_fail_tilt_deg' must be in (0, 180], got {self.cup_fail_tilt_deg}")


# Episode lengths per stage (control steps); the full task gets the three stages' budgets.
STAGE_DEFAULTS: dict[str, dict] = {
    "grasp_lift": {"stage": "grasp_lift", "episode_length": 500},
    "insert": {"stage": "insert", "episode_length": 300},
    "stir": {"stage": "stir", "episode_length": 400},
    "full": {"stage": "full", "episode_length": 1200},
}
