"""What an experiment config holds: the run's settings as dataclasses, built by :mod:`~sb3_qmix.experiments.config`."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from sb3_qmix.experiments.validation import ConfigError
from sb3_qmix.experiments.yaml_io import plain as _plain

#: expert planner names and the classes they build (module path, class name)
PLANNERS: dict[str, tuple[str, str]] = {
    "astar": ("sb3_qmix.planners.astar", "AStarPlanner"),
    "hungarian": ("sb3_qmix.planners.greedy", "HungarianPlanner"),
    "random": ("sb3_qmix.planners.random", "RandomPlanner"),
    "llm": ("sb3_qmix.planners.llm", "LLMPlanner"),
    "openai": ("sb3_qmix.planners.server", "OpenAIPlanner"),
    "rware": ("sb3_qmix.planners.rware", "RwarePlanner"),
    "lbf": ("sb3_qmix.planners.lbf", "LbfPlanner"),
}
POLICIES = ("AttnPolicy", "MlpPolicy", "RnnPolicy")  # QMIX.policy_aliases


@dataclass
class Param:
    """One dimension of the search space.

    :param key: the dotted config key (``algorithm.learning_rate``).
    :param kind: ``"float"``, ``"int"`` or ``"categorical"``.
    :param low: lower end of a range.
    :param high: upper end of a range (included).
    :param log: sample the range on a log scale.
    :param step: grid step of the range (``None``: continuous floats, 1 for ints).
    :param choices: the values of a categorical dimension.
    """

    key: str
    kind: str
    low: float | None = None
    high: float | None = None
    log: bool = False
    step: float | None = None
    choices: list[Any] | None = None

    def suggest(self, trial: Any) -> Any:
        """Sample this dimension with an Optuna trial (``trial.suggest_*``, named by the key).

        :param trial: an ``optuna.Trial``.
        :return: the value.
        """
        if self.kind == "categorical":
            return trial.suggest_categorical(self.key, self.choices)
        if self.kind == "int":
            return trial.suggest_int(self.key, int(self.low), int(self.high), step=int(self.step or 1), log=self.log)
        return trial.suggest_float(self.key, float(self.low), float(self.high), step=self.step, log=self.log)

    def to_dict(self) -> Any:
        """:return: the YAML form (a list of choices, or the range mapping)."""
        if self.kind == "categorical":
            return list(self.choices or [])
        out: dict[str, Any] = {"type": self.kind, "low": self.low, "high": self.high}
        if self.log:
            out["log"] = True
        if self.step is not None:
            out["step"] = self.step
        return out


@dataclass
class TuneSettings:
    """A validated ``tune`` block.

    :param search_space: the dimensions, by dotted key.
    :param sampler: ``"tpe"`` or ``"random"``.
    :param seed: the sampler's seed.
    :param pruner: ``"median"`` or ``"none"``.
    :param n_startup_trials: random trials before TPE, and trials before any is pruned.
    :param n_warmup_steps: env steps before a trial can be pruned (``None``: a third of the budget).
    """

    search_space: dict[str, Param] = field(default_factory=dict)
    sampler: str = "tpe"
    seed: int | None = 0
    pruner: str = "median"
    n_startup_trials: int = 5
    n_warmup_steps: int | None = None

    def to_dict(self) -> dict[str, Any]:
        """:return: the YAML form of the block (what :func:`~sb3_qmix.experiments.search_space.tune_settings` reads back)."""
        return {
            "search_space": {key: param.to_dict() for key, param in self.search_space.items()},
            "sampler": self.sampler,
            "seed": self.seed,
            "pruner": self.pruner,
            "n_startup_trials": self.n_startup_trials,
            "n_warmup_steps": self.n_warmup_steps,
        }

    def suggest(self, trial: Any) -> dict[str, Any]:
        """:return: one value per dimension, sampled with an Optuna trial (dotted keys)."""
        return {key: param.suggest(trial) for key, param in self.search_space.items()}


@dataclass
class EvalSettings:
    """How a run is evaluated (greedy policy on the PettingZoo env itself, one env, fixed seed).

    :param freq: env steps between evaluations of the curve (and one at step 0 and at the end; 0: no curve).
    :param episodes: episodes per evaluation of the curve.
    :param final_episodes: episodes of the final evaluation (``result.json``, the results table).
    :param seed: seed of the evaluation env, re-applied before each evaluation (same episodes each time).
    :param deterministic: greedy actions.
    """

    freq: int = 10_000
    episodes: int = 20
    final_episodes: int = 100
    seed: int = 10_000
    deterministic: bool = True


@dataclass
class CheckpointSettings:
    """Checkpoints of the benchmark runner (model, replay buffer, counters), for resuming.

    :param freq: env steps between checkpoints (0: none; an interrupted run then restarts from scratch).
    :param replay_buffer: also save the replay buffer (large: it holds ``buffer_size`` transitions).
        Without it a resumed run first collects ``learning_starts`` transitions, then trains.
    """

    freq: int = 25_000
    replay_buffer: bool = True


@dataclass
class ExpertSettings:
    """An expert planner and the :class:`~sb3_qmix.expert.ExpertExplorationCallback` around it.

    :param planner: one of ``PLANNERS`` (``astar``, ``hungarian``, ``random``, ``llm``, ``openai``, ``rware``, ``lbf``).
    :param planner_kwargs: keyword arguments of the planner class (for ``llm``: ``model``, ``adapter``, ...).
    :param callback_kwargs: keyword arguments of ``ExpertExplorationCallback``.
    """

    planner: str = "astar"
    planner_kwargs: dict[str, Any] = field(default_factory=dict)
    callback_kwargs: dict[str, Any] = field(default_factory=dict)


@dataclass
class ExperimentConfig:
    """One validated experiment config (see the module docstring for the YAML layout).

    :param name: experiment name.
    :param env: env name or import path.
    :param env_kwargs: env keyword arguments.
    :param n_envs: envs stepped together (``None``: QMIX's default).
    :param vectorized: use ``VecSimpleSpread`` (``None``: QMIX's default).
    :param policy: policy alias.
    :param policy_kwargs: policy keyword arguments.
    :param total_timesteps: env steps of training.
    :param seed: random seed.
    :param algorithm: other ``QMIX`` keyword arguments.
    :param expert: the expert block, or ``None``.
    :param eval: evaluation settings.
    :param checkpoint: checkpoint settings.
    :param tune: the ``sb3-qmix tune`` search space, or ``None`` (``train`` and ``benchmark`` ignore it).
    :param description: free text.
    :param source: the file it was loaded from (``None`` for a config built in code).
    """

    name: str = "qmix"
    env: str = "simple_spread_v3"
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    n_envs: int | None = None
    vectorized: bool | None = None
    policy: str = "AttnPolicy"
    policy_kwargs: dict[str, Any] = field(default_factory=dict)
    total_timesteps: int = 100_000
    seed: int = 0
    algorithm: dict[str, Any] = field(default_factory=dict)
    expert: ExpertSettings | None = None
    eval: EvalSettings = field(default_factory=EvalSettings)
    checkpoint: CheckpointSettings = field(default_factory=CheckpointSettings)
    tune: TuneSettings | None = None
    description: str = ""
    source: str | None = None

    def to_dict(self) -> dict[str, Any]:
        """:return: the config as plain YAML-ready data (what :func:`.config_from_dict` reads back)."""
        out: dict[str, Any] = {"name": self.name}
        if self.description:
            out["description"] = self.description
        out.update(
            env=self.env,
            env_kwargs=_plain(self.env_kwargs),
            n_envs=self.n_envs,
            vectorized=self.vectorized,
            policy=self.policy,
            policy_kwargs=_plain(self.policy_kwargs),
            total_timesteps=self.total_timesteps,
            seed=self.seed,
            algorithm=_plain(self.algorithm),
        )
        if self.expert is not None:
            out["expert"] = {
                "planner": self.expert.planner,
                "planner_kwargs": _plain(self.expert.planner_kwargs),
                **_plain(self.expert.callback_kwargs),
            }
        out["eval"] = dataclasses.asdict(self.eval)
        out["checkpoint"] = dataclasses.asdict(self.checkpoint)
        if self.tune is not None:
            out["tune"] = self.tune.to_dict()
        return out

    def env_key(self) -> dict[str, Any]:
        """:return: what the reference returns depend on (env, its kwargs, the evaluation episodes)."""
        return {
            "env": self.env,
            "env_kwargs": _plain(self.env_kwargs),
            "eval_seed": self.eval.seed,
            "eval_episodes": self.eval.episodes,
        }

    def qmix_kwargs(self) -> dict[str, Any]:
        """:return: keyword arguments of ``QMIX(policy, env, **kwargs)`` (without tensorboard_log / verbose)."""
        kwargs = dict(self.algorithm)
        if isinstance(kwargs.get("learning_rate"), dict):  # the YAML form of SB3's LinearSchedule
            from stable_baselines3.common.utils import LinearSchedule  # here: loading a config needs no torch

            kwargs["learning_rate"] = LinearSchedule(**kwargs["learning_rate"])
        if "train_freq" in kwargs and isinstance(kwargs["train_freq"], list):
            kwargs["train_freq"] = tuple(kwargs["train_freq"])  # SB3 takes (n, "episode") as a tuple
        policy_kwargs = dict(self.policy_kwargs)
        if isinstance(policy_kwargs.get("optimizer_class"), str):
            policy_kwargs["optimizer_class"] = optimizer_class(policy_kwargs["optimizer_class"])
        kwargs.update(
            env_kwargs=dict(self.env_kwargs) or None,
            n_envs=self.n_envs,
            vectorized=self.vectorized,
            policy_kwargs=policy_kwargs,
            seed=self.seed,
        )
        return kwargs


def optimizer_class(name: str) -> Any:
    """:return: the ``torch.optim`` class named ``name`` (``"Adam"`` or ``"torch.optim.Adam"``)."""
    import torch

    short = name.rsplit(".", 1)[-1]
    optimizer = getattr(torch.optim, short, None)
    if not (isinstance(optimizer, type) and issubclass(optimizer, torch.optim.Optimizer)):
        raise ConfigError(
            f"policy_kwargs.optimizer_class: {name!r} is not a torch.optim optimizer. Fix: e.g. 'Adam' or 'RMSprop'."
        )
    return optimizer
