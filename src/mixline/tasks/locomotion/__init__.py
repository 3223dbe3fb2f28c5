"""Gymnasium's Ant and Humanoid (v5 definitions) as batched tasks on the mixline backends."""
from mixline.tasks.locomotion.task import ROBOT_DEFAULTS, LocomotionConfig, LocomotionTask, build_model

__all__ = ["ROBOT_DEFAULTS", "LocomotionConfig", "LocomotionTask", "build_model"]
