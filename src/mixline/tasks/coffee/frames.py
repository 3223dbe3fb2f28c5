"""The TCP frame each arm takes its object with (the task's grasp, used by its reward terms and by
the scripted expert)."""
from __future__ import annotations

import math

import numpy as np


def grasp_frame(obj: str) -> np.ndarray:
    """TCP orientation (columns: TCP x, y, z in world) for grasping `obj` at rest."""
    if obj == "spoon":  # straight down, fingers closing across the handle
        return np.diag([1.0, -1.0, -1.0])
    a = math.radians(60)  # cup: pitched 60 deg down, fingers closing horizontally
    z = np.array([math.cos(a), 0, -math.sin(a)])
    y = np.array([0, -1.0, 0])
    return np.column_stack([np.cross(y, z), y, z])
