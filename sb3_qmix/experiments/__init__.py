"""Experiments: YAML configs, the resumable benchmark runner, hyper-parameter search, evaluation curves, plots and GIFs.

The pieces behind ``sb3-qmix train CONFIG``, ``benchmark``, ``tune``, ``plot`` and ``eval``; each works on
its own from Python too. Names are imported on first access, so importing the config module
does not pull in matplotlib or rliable.

Needs the ``experiments`` extra for YAML, plots and bootstrap CIs: ``pip install 'sb3_qmix[experiments]'``.
"""

from typing import Any

_LAZY = {
    "ConfigError": "sb3_qmix.experiments.config",
    "ExperimentConfig": "sb3_qmix.experiments.config",
    "Suite": "sb3_qmix.experiments.suite",
    "load_config": "sb3_qmix.experiments.config",
    "load_suite": "sb3_qmix.experiments.suite",
    "make_model": "sb3_qmix.experiments.build",
    "make_expert_callback": "sb3_qmix.experiments.build",
    "EvalCurveCallback": "sb3_qmix.experiments.evaluation",
    "reference_returns": "sb3_qmix.experiments.evaluation",
    "RunCheckpointCallback": "sb3_qmix.experiments.checkpoints",
    "latest_checkpoint": "sb3_qmix.experiments.checkpoints",
    "run_suite": "sb3_qmix.experiments.runner",
    "make_launcher": "sb3_qmix.experiments.launchers",
    "TuneSettings": "sb3_qmix.experiments.settings",
    "tune": "sb3_qmix.experiments.tuning",
    "make_report": "sb3_qmix.experiments.plotting",
    "UncertaintyGatedPolicy": "sb3_qmix.experiments.rendering",
    "record_episode_gif": "sb3_qmix.experiments.rendering",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = sorted(_LAZY)
