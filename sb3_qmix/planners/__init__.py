"""Expert planners: choose joint actions from observations (no learning, no QMIX import).

``LLMPlanner`` is loaded on first access, so importing this package never imports
transformers or torch's model code.
"""

from typing import Any

from sb3_qmix.planners.allocation import AllocationPrompt
from sb3_qmix.planners.astar import AStarPlanner
from sb3_qmix.planners.base import BasePlanner, check_actions, masked_argmin
from sb3_qmix.planners.greedy import HungarianPlanner, hungarian_assignment
from sb3_qmix.planners.grid import GridPlanner, GridTask
from sb3_qmix.planners.lbf import LbfPlanner, LbfTask
from sb3_qmix.planners.prompts import AnswerParseError, ConversationTemplate, PlannerError, PlanningPrompt, Prompt
from sb3_qmix.planners.random import RandomPlanner
from sb3_qmix.planners.rware import RwarePlanner, RwareTask
from sb3_qmix.planners.server import OpenAIPlanner
from sb3_qmix.planners.tasks import (
    PointMassDynamics,
    SimpleSpreadTask,
    TaskAdapter,
    WorldView,
    get_task,
    register_task,
)

_LAZY = {"LLMPlanner": "sb3_qmix.planners.llm"}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "AStarPlanner",
    "AllocationPrompt",
    "AnswerParseError",
    "BasePlanner",
    "ConversationTemplate",
    "GridPlanner",
    "GridTask",
    "HungarianPlanner",
    "LLMPlanner",
    "LbfPlanner",
    "LbfTask",
    "OpenAIPlanner",
    "PlannerError",
    "PlanningPrompt",
    "PointMassDynamics",
    "Prompt",
    "RandomPlanner",
    "RwarePlanner",
    "RwareTask",
    "SimpleSpreadTask",
    "TaskAdapter",
    "WorldView",
    "check_actions",
    "get_task",
    "hungarian_assignment",
    "masked_argmin",
    "register_task",
]
