"""Goal term: each robot's pull toward its own goal position (the dispersal task).

A pure kernel like the others in :mod:`swarmlink.law`: it needs only the robot's own
position and its own goal.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

__all__ = ["goal_control"]


def goal_control(
    position_m: NDArray[np.float64],
    goals_m: NDArray[np.float64],
    speed_mps: float,
    slowdown_m: float,
) -> NDArray[np.float64]:
    """(n, m) velocity toward each robot's goal: ``speed`` far away, linear inside
    ``slowdown_m`` (0 at the goal)."""
    to_goal = goals_m - position_m
    dist = np.linalg.norm(to_goal, axis=1)
    scale = speed_mps * np.minimum(dist / max(slowdown_m, 1e-9), 1.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        unit = np.where(dist[:, None] > 0, to_goal / np.maximum(dist, 1e-300)[:, None], 0.0)
    return unit * scale[:, None]
