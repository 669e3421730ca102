"""Turn a validated :class:`~sb3_qmix.experiments.config.ExperimentConfig` into objects: envs, model, expert."""

from __future__ import annotations

import importlib
import inspect
import os
from typing import Any

from stable_baselines3.common.vec_env import VecEnv

from sb3_qmix.envs.make import env_from_name, make_ma_vec_env
from sb3_qmix.experiments.config import PLANNERS, ConfigError, ExperimentConfig, ExpertSettings
from sb3_qmix.expert import ExpertExplorationCallback
from sb3_qmix.qmix import QMIX


def make_train_env(config: ExperimentConfig, seed: int | None = None) -> VecEnv:
    """The training VecEnv, built as ``QMIX(policy, config.env, ...)`` builds it from a name.

    :param config: the config.
    :param seed: seed of the first env (default: ``config.seed``).
    :return: the VecEnv.
    """
    seed = config.seed if seed is None else seed
    return env_from_name(config.env, config.n_envs, seed, config.env_kwargs or None, config.vectorized)


def make_eval_env(config: ExperimentConfig) -> VecEnv:
    """One env of the PettingZoo env itself (never the vectorized port), seeded with ``config.eval.seed``.

    :param config: the config.
    :return: the VecEnv.
    """
    return make_ma_vec_env(
        config.env, n_envs=1, seed=config.eval.seed, env_kwargs=config.env_kwargs or None, vectorized=False
    )


def make_model(
    config: ExperimentConfig, env: VecEnv | None = None, tensorboard_log: str | None = None, verbose: int = 0
) -> QMIX:
    """Build the QMIX model of a config.

    :param config: the config.
    :param env: the training env (default: :func:`make_train_env`).
    :param tensorboard_log: TensorBoard folder (``None``: no TensorBoard).
    :param verbose: SB3 verbosity.
    :return: the model, not trained.
    """
    kwargs = config.qmix_kwargs()
    for key in ("env_kwargs", "n_envs", "vectorized"):  # used by make_train_env
        kwargs.pop(key)
    env = env if env is not None else make_train_env(config)
    return QMIX(config.policy, env, tensorboard_log=tensorboard_log, verbose=verbose, **kwargs)


def check_expert_files(config: ExperimentConfig) -> None:
    """Fail early when a file the expert needs is missing (a fine-tuned LLM's adapter folder).

    :param config: the config.
    :raises ConfigError: naming the path and how to make it.
    """
    expert = config.expert
    if expert is None or expert.planner != "llm":
        return
    adapter = expert.planner_kwargs.get("adapter")
    if adapter is not None and not os.path.isdir(adapter):
        mode = expert.planner_kwargs.get("mode") or "actions"
        raise ConfigError(
            f"{config.source or config.name}: expert.planner_kwargs.adapter: the LoRA adapter folder {adapter!r} does "
            f"not exist (relative paths are from the current directory, {os.getcwd()}). Fix: make it with "
            f"`sb3-qmix collect --mode {mode} -o expert.jsonl` then `sb3-qmix finetune expert.jsonl -o {adapter}`, or point "
            "'adapter' at an existing adapter."
        )


def make_planner(expert: ExpertSettings, seed: int | None = None, env: Any = None) -> Any:
    """Build the expert's planner.

    :param expert: the expert settings.
    :param seed: seed of a ``random`` planner without its own ``seed``.
    :param env: the env the planner will act in (``None``: the planner's default task). A planner
        class with a ``task`` argument gets it there unless ``planner_kwargs`` names a task, so the
        task adapter is looked up from the env and a planner made for another env fails here.
    :return: the planner.
    :raises TypeError: when the planner does not fit ``env`` (e.g. ``lbf`` for RWARE).
    :raises ValueError: when no task adapter is registered for ``env``.
    """
    module, cls_name = PLANNERS[expert.planner]
    kwargs = dict(expert.planner_kwargs)
    if expert.planner == "random":
        kwargs.setdefault("seed", seed)
    if "bounds" in kwargs:
        kwargs["bounds"] = tuple(kwargs["bounds"])
    try:
        cls = getattr(importlib.import_module(module), cls_name)
        if env is not None and "task" in inspect.signature(cls).parameters:
            kwargs.setdefault("task", env)
        return cls(**kwargs)
    except ImportError as exc:
        extra = "llm" if expert.planner == "llm" else "all"
        raise ImportError(
            f"The {expert.planner!r} planner needs more packages ({exc}). Fix: pip install 'sb3_qmix[{extra}]'."
        ) from exc


def make_expert_callback(config: ExperimentConfig, verbose: int = 0) -> ExpertExplorationCallback | None:
    """Build the config's :class:`~sb3_qmix.expert.ExpertExplorationCallback` (``None`` without an expert).

    :param config: the config.
    :param verbose: the callback's verbosity.
    :return: the callback, or ``None``.
    """
    if config.expert is None:
        return None
    check_expert_files(config)
    planner = make_planner(config.expert, seed=config.seed)
    kwargs = dict(config.expert.callback_kwargs)
    kwargs.setdefault("verbose", verbose)
    return ExpertExplorationCallback(planner, **kwargs)
