"""Where :class:`ExpertExplorationCallback` lived before it got the package :mod:`sb3_qmix.expert`; kept for imports."""

from sb3_qmix.expert.callback import ExpertExplorationCallback
from sb3_qmix.expert.planner_calls import available_actions

__all__ = ["ExpertExplorationCallback", "available_actions"]
