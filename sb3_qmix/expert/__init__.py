"""Expert exploration: a planner acts where QMIX's ensemble is unsure, and its steps teach the learner.

One concept per module: :mod:`~sb3_qmix.expert.gate` (the uncertainty threshold),
:mod:`~sb3_qmix.expert.schedules` (warm-up and jump start), :mod:`~sb3_qmix.expert.stalls` (stall
rescue), :mod:`~sb3_qmix.expert.budgets`,
:mod:`~sb3_qmix.expert.planner_calls` (asking the planner, timeouts, failures),
:mod:`~sb3_qmix.expert.demonstrations` (DQfD's margin loss, demonstrations, advice labels),
:mod:`~sb3_qmix.expert.recording`, and :mod:`~sb3_qmix.expert.callback`, the SB3 callback that
composes them.
"""

from sb3_qmix.expert.callback import ExpertExplorationCallback
from sb3_qmix.expert.gate import UncertaintyGate
from sb3_qmix.expert.planner_calls import available_actions

__all__ = ["ExpertExplorationCallback", "UncertaintyGate", "available_actions"]
