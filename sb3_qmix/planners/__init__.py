"""Expert planners: choose joint actions from observations (no learning, no QMIX import)."""

from sb3_qmix.planners.astar import AStarPlanner
from sb3_qmix.planners.base import BasePlanner, check_actions, masked_argmin
from sb3_qmix.planners.greedy import HungarianPlanner, hungarian_assignment
from sb3_qmix.planners.tasks import (
    PointMassDynamics,
    SimpleSpreadTask,
    TaskAdapter,
    WorldView,
    get_task,
    register_task,
)

__all__ = [
    "AStarPlanner",
    "BasePlanner",
    "HungarianPlanner",
    "PointMassDynamics",
    "SimpleSpreadTask",
    "TaskAdapter",
    "WorldView",
    "check_actions",
    "get_task",
    "hungarian_assignment",
    "masked_argmin",
    "register_task",
]
