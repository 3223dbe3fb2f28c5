"""Configuration of the coffee-stirring tasks (every key overridable via make_env / --set)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from mixline.config import require

Stage = Literal["grasp_lift", "insert", "stir", "full"]


@dataclass(frozen=True)
class CoffeeConfig:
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
    state_bank: str = ""  # .npz of saved full physics states to reset from (instead of the home pose)
    # Stage-1 success: both objects held by both fingers of their gripper and lifted this high
    # above their rest height, for this many consecutive control steps.
    lift_height: float = 0.10
    success_hold_steps: int = 10
    terminate_on_success: bool = False
    # Stage 2: tip at least this far below the rim, inside the cup, cup tilted less than upright_deg.
    insert_depth: float = 0.01
    upright_deg: float = 20.0
    # Stage 3: turns swept by the tip about the cup axis, with spoon-cup contact force below this (N).
    stir_turns: float = 1.0
    stir_max_force: float = 5.0
    # Failures (terminations, not time-outs).
    fall_margin: float = 0.05  # an object this far below its rest height has been dropped
    cup_fail_tilt_deg: float = 60.0  # cup tipped over
    max_object_height: float = 1.0  # an object this high above the table has been ejected
    drop_grace_steps: int = 10  # insert/stir: an object out of its gripper this long has been dropped

    def validate(self) -> None:
        require(self.episode_length > 0, f"config key 'episode_length' must be > 0, got {self.episode_length}")
        require(self.control_dt > 0, f"config key 'control_dt' must be > 0, got {self.control_dt}")
        require(self.substeps > 0, f"config key 'substeps' must be > 0, got {self.substeps}")
        require(self.action_scale > 0, f"config key 'action_scale' must be > 0, got {self.action_scale}")
        require(self.joint_noise >= 0, f"config key 'joint_noise' must be >= 0, got {self.joint_noise}")
        require(self.obs_clip > 0, f"config key 'obs_clip' must be > 0, got {self.obs_clip}")
        require(self.num_threads >= 0, f"config key 'num_threads' must be >= 0, got {self.num_threads}")
        require(self.lift_height > 0, f"config key 'lift_height' must be > 0, got {self.lift_height}")
        require(self.success_hold_steps >= 1,
                f"config key 'success_hold_steps' must be >= 1, got {self.success_hold_steps}")
        require(self.fall_margin > 0, f"config key 'fall_margin' must be > 0, got {self.fall_margin}")
        require(0 < self.cup_fail_tilt_deg <= 180,
                f"config key 'cup_fail_tilt_deg' must be in (0, 180], got {self.cup_fail_tilt_deg}")


# Episode lengths per stage (control steps); the full task gets the three stages' budgets.
STAGE_DEFAULTS: dict[str, dict] = {
    "grasp_lift": {"stage": "grasp_lift", "episode_length": 500},
    "insert": {"stage": "insert", "episode_length": 300},
    "stir": {"stage": "stir", "episode_length": 400},
    "full": {"stage": "full", "episode_length": 1200},
}
