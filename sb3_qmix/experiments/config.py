"""Experiment configs: YAML files of one training run, merged over their ``base`` and validated on load.

An experiment config describes one training run (in the rl-baselines3-zoo spirit):

.. code-block:: yaml

    base: exp2_qmix_attn.yaml      # optional: start from another config (path relative to this file)
    env: simple_spread_v3
    env_kwargs: {N: 3}
    n_envs: 8                      # null: QMIX's default (8 VecSimpleSpread worlds for simple_spread)
    policy: AttnPolicy
    policy_kwargs: {embed_dim: 32}
    total_timesteps: 100_000
    algorithm:                     # keyword arguments of sb3_qmix.QMIX
      ensemble_size: 5
      learning_rate: {start: 2.0e-3, end: 2.0e-5}   # or a number; a mapping decays linearly over the run
    expert:                        # optional: an ExpertExplorationCallback
      planner: astar               # astar | hungarian | random | llm | openai | rware | lbf
      planner_kwargs: {}           # keyword arguments of the planner class
      target_query_rate: 0.1       # ... and of ExpertExplorationCallback
    eval: {freq: 5000, episodes: 20, final_episodes: 100, seed: 10000}
    checkpoint: {freq: 20000, replay_buffer: true}
    tune:                          # optional: the search space of sb3-qmix tune (see search_space)
      search_space:
        algorithm.learning_rate: {low: 1e-4, high: 1e-2, log: true}

Keys are checked against the real signatures (``QMIX.__init__``, the policy and its agent
network, ``ExpertExplorationCallback.__init__``, the planner class, the env factory), so a
typo fails on load with the file, the key, the allowed values and a "did you mean".

The module reads top to bottom: the allowed keys, the signatures they are checked against,
``base`` resolution and :func:`load_config`, then :func:`config_from_dict`, block by block. The
pieces it builds on live beside it: the dataclasses in :mod:`~sb3_qmix.experiments.settings`,
the checks in :mod:`~sb3_qmix.experiments.validation`, the YAML in
:mod:`~sb3_qmix.experiments.yaml_io`; suites are in :mod:`~sb3_qmix.experiments.suite`. Their
public names are importable from here too.
"""

from __future__ import annotations

import copy
import importlib
import inspect
import math
import os
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from sb3_qmix.experiments.settings import (
    PLANNERS,
    POLICIES,
    CheckpointSettings,
    EvalSettings,
    ExperimentConfig,
    ExpertSettings,
    optimizer_class,
)
from sb3_qmix.experiments.validation import (
    ConfigError,
    as_int,
    check_choice,
    check_keys,
    check_linear_schedule,
    check_value,
    is_int,
    is_number,
    mapping,
    signature_params,
    unknown_key,
)
from sb3_qmix.experiments.yaml_io import parse_value, read_yaml, write_yaml

__all__ = [  # what this module offered before the split stays importable from it (Suite, load_suite: see __getattr__)
    "DEFAULT_CONFIG", "PLANNERS", "POLICIES", "TOP_LEVEL_KEYS", "CheckpointSettings", "ConfigError", "EvalSettings",
    "ExperimentConfig", "ExpertSettings", "config_from_dict", "load_config", "merge",
    "parse_value", "read_yaml", "save_config", "write_yaml",
]  # fmt: skip

#: the built-in config of ``sb3-qmix train`` without CONFIG (shipped as package data)
DEFAULT_CONFIG = Path(__file__).with_name("default.yaml")

TOP_LEVEL_KEYS = {
    "base": "another config this one starts from (path relative to this file)",
    "name": "experiment name (default: the file name without .yaml)",
    "description": "free text",
    "env": "mpe2 name, built-in name (two_step_v0) or package.module:factory",
    "env_kwargs": "keyword arguments of the env",
    "n_envs": "envs stepped together (null: QMIX's default)",
    "vectorized": "use the batched VecSimpleSpread (null: QMIX's default, true for simple_spread_v3)",
    "policy": f"one of {', '.join(POLICIES)}",
    "policy_kwargs": "keyword arguments of the policy and its agent network",
    "total_timesteps": "env steps of training",
    "seed": "random seed (the benchmark runner sets it per run)",
    "algorithm": "keyword arguments of sb3_qmix.QMIX",
    "expert": "expert exploration block (planner, planner_kwargs, ExpertExplorationCallback arguments)",
    "eval": "evaluation curve: freq, episodes, final_episodes, seed, deterministic",
    "checkpoint": "checkpoints of the benchmark runner: freq, replay_buffer",
    "tune": "the search space of sb3-qmix tune: search_space, sampler, pruner, seed, n_startup_trials",
}
# QMIX arguments that are top-level keys or set by the tools (tensorboard_log, verbose, seed).
_ALGORITHM_ELSEWHERE = {"env_kwargs", "n_envs", "vectorized", "policy_kwargs", "seed", "policy"}
_ALGORITHM_EXCLUDED = {"self", "env", "tensorboard_log", "verbose", "_init_setup_model"} | _ALGORITHM_ELSEWHERE
# ExpertExplorationCallback arguments a YAML file cannot express (callables, in-memory lists).
_EXPERT_EXCLUDED = {"self", "planner", "query_schedule", "recorder", "record"}
# Policy arguments the algorithm passes itself.
_POLICY_EXCLUDED = {"self", "observation_space", "action_space", "lr_schedule", "mixer", "obs_dim", "n_agents", "n_actions"}
_PLANNER_EXCLUDED = {"self"}


# ---------------------------------------------------------------------------------------------
# the signatures keys are checked against
# ---------------------------------------------------------------------------------------------


def _env_params(env: str) -> dict[str, inspect.Parameter] | None:
    """Keyword arguments the env factory takes (``None``: unknown, e.g. a ``**kwargs`` factory)."""
    import warnings

    from sb3_qmix.envs.make import env_factory

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # an mpe2 name of another release: building the env warns
        factory = env_factory(env)
    params = signature_params(factory, {"self"})
    if params or not any(p.kind == inspect.Parameter.VAR_KEYWORD for p in inspect.signature(factory).parameters.values()):
        return params
    # mpe2: parallel_env(**kwargs) is PettingZoo's wrapper (in pettingzoo.utils.conversions) around raw_env
    from sb3_qmix.envs.mpe2_versions import resolve_mpe2_name

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        installed = resolve_mpe2_name(env) if ":" not in env else None
    module = importlib.import_module(f"mpe2.{installed}" if installed else factory.__module__)
    raw = getattr(module, "raw_env", None)
    return signature_params(raw, {"self"}) if raw is not None else None


def _policy_params(policy: str) -> dict[str, inspect.Parameter]:
    from sb3_qmix.qmix import QMIX

    cls = QMIX.policy_aliases[policy]
    params: dict[str, inspect.Parameter] = {}
    for klass in cls.__mro__:
        if "__init__" in vars(klass) and klass.__module__.startswith("sb3_qmix"):
            for name, p in signature_params(vars(klass)["__init__"], _POLICY_EXCLUDED).items():
                params.setdefault(name, p)
    agent_class = getattr(cls, "agent_class", None)
    if agent_class is not None:
        for name, p in signature_params(agent_class.__init__, _POLICY_EXCLUDED).items():
            params.setdefault(name, p)
    params.pop("agent_kwargs", None)
    return params


# ---------------------------------------------------------------------------------------------
# loading: base files, overrides, which file set a key
# ---------------------------------------------------------------------------------------------


def merge(base: Mapping[str, Any], override: Mapping[str, Any]) -> dict[str, Any]:
    """Merge ``override`` into ``base``: mappings key by key (recursively), other values replaced.

    :param base: the starting data.
    :param override: what changes (``None`` values replace too, e.g. ``expert: null`` removes the expert).
    :return: a new dict.
    """
    out = copy.deepcopy(dict(base))
    for key, value in override.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def _check_top_keys(data: Mapping[str, Any], file: str) -> None:
    from sb3_qmix.qmix import QMIX

    algorithm_keys = set(signature_params(QMIX.__init__, _ALGORITHM_EXCLUDED))
    hints = {key: f"{key!r} is a QMIX argument: put it under 'algorithm:'." for key in algorithm_keys}
    check_keys(data, list(TOP_LEVEL_KEYS), file, "", hints)


def _leaf_paths(data: Mapping[str, Any], prefix: str = "") -> list[str]:
    """Dotted paths of every key in ``data``, mappings and their leaves."""
    out = []
    for key, value in data.items():
        path = f"{prefix}{key}"
        out.append(path)
        if isinstance(value, Mapping):
            out.extend(_leaf_paths(value, f"{path}."))
    return out


def _resolve_bases(path: Path, seen: tuple[Path, ...] = ()) -> tuple[dict[str, Any], dict[str, str]]:
    """Read a config file and the chain of ``base:`` files under it, merged, each file's top-level keys checked.

    :return: the merged data, and for each dotted key path the file that set it last.
    """
    if path.resolve() in {p.resolve() for p in seen}:
        raise ConfigError(f"{path}: the 'base' chain loops back to this file ({' -> '.join(map(str, (*seen, path)))}).")
    data = read_yaml(path)
    if data is None:
        data = {}
    if not isinstance(data, Mapping):
        raise ConfigError(f"{path}: an experiment config must be a mapping of keys, got {type(data).__name__}.")
    _check_top_keys(data, str(path))
    data = dict(data)
    base = data.pop("base", None)
    origin = dict.fromkeys(_leaf_paths(data), str(path))
    if base is None:
        return data, origin
    if not isinstance(base, str):
        raise ConfigError(f"{path}: 'base' must be a file path, got {base!r}.")
    base_path = (path.parent / base) if not os.path.isabs(base) else Path(base)
    base_data, base_origin = _resolve_bases(base_path, (*seen, path))
    merged = merge(base_data, data)
    if "name" not in data:
        merged.pop("name", None)  # the name comes from this file, not the base
    return merged, {**base_origin, **origin}


def _blame(exc: ConfigError, label: str, origin: Mapping[str, str]) -> ConfigError:
    """Re-address an error on merged data to the file that set the offending key."""
    if exc.key is None:
        return exc
    parts = exc.key.split(".")
    for n in range(len(parts), 0, -1):
        file = origin.get(".".join(parts[:n]))
        if file is not None:
            message = str(exc)
            if file != label and message.startswith(f"{label}: "):
                return ConfigError(f"{file}: {message[len(label) + 2 :]}", key=exc.key)
            return exc
    return exc


def load_config(
    path: str | os.PathLike[str] | None = None,
    overrides: Mapping[str, Any] | None = None,
    name: str | None = None,
    overrides_source: str | None = None,
) -> ExperimentConfig:
    """Load and validate an experiment config.

    :param path: the YAML file (``None``: the built-in default, :data:`DEFAULT_CONFIG`).
    :param overrides: data merged over the file's (see :func:`merge`), validated with it.
    :param name: the experiment's name (default: the ``name`` key, else the file name without ``.yaml``).
    :param overrides_source: how errors in ``overrides`` name their origin (e.g. the suite file).
    :return: the config.
    :raises ConfigError: naming the file, the bad key and the allowed values.
    """
    file = Path(path) if path is not None else DEFAULT_CONFIG
    data, origin = _resolve_bases(file)
    label = str(file)
    if overrides:
        source = overrides_source or f"{label} (overrides)"
        overrides = mapping(overrides, source, "overrides")
        _check_top_keys(overrides, source)
        if "base" in overrides:
            raise ConfigError(f"{source}: 'base' cannot be overridden.")
        data = merge(data, overrides)
        origin.update(dict.fromkeys(_leaf_paths(overrides), source))
    try:
        config = config_from_dict(data, label)
    except ConfigError as exc:
        raise _blame(exc, label, origin) from None
    if name is not None:
        config.name = name
    elif "name" not in data:
        config.name = file.stem
    config.source = str(file)
    return config


# ---------------------------------------------------------------------------------------------
# validation, block by block
# ---------------------------------------------------------------------------------------------


def config_from_dict(data: Mapping[str, Any], file: str = "<config>") -> ExperimentConfig:
    """Validate config data (a parsed YAML file, its ``base`` already merged).

    :param data: the data.
    :param file: how errors name its origin.
    :return: the config.
    :raises ConfigError: on an unknown key, a value of the wrong type or an unknown choice.
    """
    data = mapping(data, file, "config")
    _check_top_keys(data, file)
    if "base" in data:
        raise ConfigError(f"{file}: 'base' must be resolved before validation. Fix: use load_config(path).")
    config = ExperimentConfig()
    _env_block(data, file, config)
    _policy_block(data, file, config)
    config.total_timesteps = as_int(data.get("total_timesteps", config.total_timesteps), file, "total_timesteps", 1)
    config.seed = as_int(data.get("seed", config.seed), file, "seed", 0)
    if "name" in data:
        if not isinstance(data["name"], str) or not re.fullmatch(r"[\w.\-]+", data["name"]):
            raise ConfigError(
                f"{file}: 'name' must be a non-empty string of letters, digits, '_', '-', '.', got {data['name']!r}."
            )
        config.name = data["name"]
    config.description = str(data.get("description") or "")
    config.algorithm = _algorithm_block(data, file)
    if data.get("expert") is not None:
        config.expert = _expert_settings(mapping(data["expert"], file, "expert"), file)
        if config.expert.callback_kwargs.get("gate_signal", "ensemble_std") == "ensemble_std":
            _check_ensemble_for_expert(config.algorithm, file)
    config.eval = _settings(EvalSettings, data.get("eval"), file, "eval")
    config.checkpoint = _settings(CheckpointSettings, data.get("checkpoint"), file, "checkpoint")
    if data.get("tune") is not None:  # each search-space key is checked by validating this config with it in place
        from sb3_qmix.experiments.search_space import tune_settings

        config.tune = tune_settings(data["tune"], {k: v for k, v in data.items() if k != "tune"}, file, config_from_dict)
    return config


def _env_block(data: Mapping[str, Any], file: str, config: ExperimentConfig) -> None:
    """``env``, ``env_kwargs`` (checked against the env's factory, or VecSimpleSpread's), ``n_envs``, ``vectorized``."""
    from sb3_qmix.envs.mpe2_versions import is_simple_spread
    from sb3_qmix.envs.suggest import is_known_env_name, known_env_names, unknown_gym_id_message

    env = data.get("env", config.env)
    if not isinstance(env, str):
        raise ConfigError(f"{file}: 'env' must be a string, got {env!r}.")
    if ":" not in env and not is_known_env_name(env):  # another mpe2 release's name builds, as in Python
        check_choice(env, known_env_names(), file, "env")
    config.env = env
    config.env_kwargs = mapping(data.get("env_kwargs"), file, "env_kwargs")
    config.n_envs = None if data.get("n_envs") is None else as_int(data["n_envs"], file, "n_envs", minimum=1)
    vectorized = data.get("vectorized")
    if vectorized is not None and not isinstance(vectorized, bool):
        raise ConfigError(f"{file}: 'vectorized' must be true, false or null, got {vectorized!r}.")
    config.vectorized = vectorized
    uses_vec = vectorized if vectorized is not None else is_simple_spread(env)
    if uses_vec and not is_simple_spread(env):
        raise ConfigError(f"{file}: 'vectorized: true' is only available for env simple_spread_v3 / v4, got {env!r}.")
    try:
        env_params = _env_params(env)
    except ValueError as exc:
        raise ConfigError(f"{file}: 'env': {unknown_gym_id_message(env) or exc}", key="env") from None
    if uses_vec:
        from sb3_qmix.envs.vec_simple_spread import VecSimpleSpread

        vec_params = signature_params(VecSimpleSpread.__init__, {"self", "n_envs", "reward_aggregation", "seed"})
        allowed_env = sorted([*vec_params, "continuous_actions"])
        for key in config.env_kwargs:
            if key not in allowed_env and env_params is not None and key in env_params:
                raise unknown_key(
                    file, "env_kwargs", key, allowed_env,
                    " (the batched VecSimpleSpread takes fewer keyword arguments than mpe2; set 'vectorized: false' "
                    "to step mpe2's env with them)", suggest=False,
                )  # fmt: skip
            if key not in allowed_env:
                raise unknown_key(file, "env_kwargs", key, allowed_env)
    if env_params is not None:
        for key, value in config.env_kwargs.items():
            if key not in env_params:
                raise unknown_key(file, "env_kwargs", key, list(env_params))
            config.env_kwargs[key] = check_value(value, env_params[key], file, f"env_kwargs.{key}")


def _policy_block(data: Mapping[str, Any], file: str, config: ExperimentConfig) -> None:
    """``policy`` and ``policy_kwargs`` (checked against the policy and its agent network)."""
    policy = data.get("policy", config.policy)
    check_choice(policy, POLICIES, file, "policy")
    config.policy = policy
    config.policy_kwargs = mapping(data.get("policy_kwargs"), file, "policy_kwargs")
    policy_params = _policy_params(policy)
    for key, value in config.policy_kwargs.items():
        if key not in policy_params:
            others = [p for p in POLICIES if p != policy and key in _policy_params(p)]
            hint = f" {key!r} is an argument of {' / '.join(others)}, not of {policy}." if others else ""
            raise unknown_key(file, "policy_kwargs", key, list(policy_params), hint, suggest=not others)
        if key != "optimizer_class":
            config.policy_kwargs[key] = check_value(value, policy_params[key], file, f"policy_kwargs.{key}")
    if "rnn_type" in config.policy_kwargs:
        check_choice(config.policy_kwargs["rnn_type"], ("gru", "lstm"), file, "policy_kwargs.rnn_type")
    if isinstance(config.policy_kwargs.get("optimizer_class"), str):
        optimizer_class(config.policy_kwargs["optimizer_class"])


def _algorithm_block(data: Mapping[str, Any], file: str) -> dict[str, Any]:
    """:return: the ``algorithm`` block, checked against ``QMIX.__init__`` (a learning rate may be a schedule)."""
    from sb3_qmix.qmix import QMIX

    algorithm = mapping(data.get("algorithm"), file, "algorithm")
    qmix_params = signature_params(QMIX.__init__, _ALGORITHM_EXCLUDED)
    hints = {key: f"{key!r} is a top-level key, not an 'algorithm' one." for key in _ALGORITHM_ELSEWHERE}
    hints.update(tensorboard_log="The tools set tensorboard_log (train: --log-dir; benchmark: each run's folder).")
    for key, value in algorithm.items():
        if key not in qmix_params:
            raise unknown_key(
                file, "algorithm", key, list(qmix_params), f" {hints.get(key, '')}".rstrip(), suggest=key not in hints
            )
        if key == "learning_rate" and isinstance(value, Mapping):  # {start, end, end_fraction}: linear decay
            algorithm[key] = check_linear_schedule(value, file, "algorithm.learning_rate")
        elif key == "learning_rate" and not is_number(value):
            raise ConfigError(
                f"{file}: 'algorithm.learning_rate' must be a number (e.g. 5.0e-4) or a linear schedule "
                f"{{start: 2.0e-3, end: 2.0e-5}} (optionally with end_fraction), got {value!r}.",
                key="algorithm.learning_rate",
            )
        else:
            algorithm[key] = check_value(value, qmix_params[key], file, f"algorithm.{key}")
    if "mixer" in algorithm:
        check_choice(algorithm["mixer"], ("qmix", "vdn"), file, "algorithm.mixer")
    if isinstance(algorithm.get("train_freq"), list):
        tf = algorithm["train_freq"]
        if len(tf) != 2 or not is_int(tf[0]) or tf[1] not in ("step", "episode"):
            raise ConfigError(f"{file}: 'algorithm.train_freq' must be an integer or [n, step|episode], got {tf!r}.")
    return algorithm


def _check_ensemble_for_expert(algorithm: Mapping[str, Any], file: str) -> None:
    """An expert is gated on the ensemble's uncertainty: refuse a config without an ensemble."""
    from sb3_qmix.qmix import QMIX

    default = signature_params(QMIX.__init__, _ALGORITHM_EXCLUDED)["ensemble_size"].default
    ensemble = algorithm.get("ensemble_size", default)
    if ensemble < 2:
        raise ConfigError(
            f"{file}: an 'expert' needs the model's uncertainty from a mixer ensemble, but algorithm.ensemble_size "
            f"is {ensemble}. Fix: set 'algorithm: {{ensemble_size: 5}}' (any size >= 2), or gate on the learner's "
            "near-ties with 'expert: {gate_signal: action_gap}'."
        )


def _settings(cls: type, value: Any, file: str, where: str) -> Any:
    raw = mapping(value, file, where)
    params = signature_params(cls, {"self"})
    check_keys(raw, list(params), file, where)
    out = {}
    for key, item in raw.items():
        out[key] = check_value(item, params[key], file, f"{where}.{key}")
        if is_int(out[key]) and out[key] < 0 and key != "seed":
            raise ConfigError(f"{file}: '{where}.{key}' must be >= 0, got {out[key]}.")
    settings = cls(**out)
    if isinstance(settings, EvalSettings) and (settings.episodes < 1 or settings.final_episodes < 1):
        raise ConfigError(f"{file}: 'eval.episodes' and 'eval.final_episodes' must be >= 1.")
    return settings


def _expert_settings(raw: dict[str, Any], file: str) -> ExpertSettings:
    from sb3_qmix.expert import ExpertExplorationCallback

    callback_params = signature_params(ExpertExplorationCallback.__init__, _EXPERT_EXCLUDED)
    allowed = ["planner", "planner_kwargs", *callback_params]
    hints = {
        "query_schedule": "A YAML file cannot hold a function; use ExpertExplorationCallback in Python for a schedule.",
        "recorder": "A YAML file cannot hold a function; use record_path to write expert steps to a JSONL file.",
        "record": "Use record_path: a file survives the run, an in-memory list does not.",
    }
    check_keys(raw, allowed, file, "expert", hints)
    planner = raw.get("planner", "astar")
    check_choice(planner, list(PLANNERS), file, "expert.planner")
    planner_kwargs = mapping(raw.get("planner_kwargs"), file, "expert.planner_kwargs")
    module, cls_name = PLANNERS[planner]
    planner_cls = getattr(importlib.import_module(module), cls_name)
    planner_params = signature_params(planner_cls.__init__, _PLANNER_EXCLUDED)
    for key, value in planner_kwargs.items():
        if key not in planner_params:
            raise unknown_key(file, "expert.planner_kwargs", key, list(planner_params), f" ({cls_name} arguments)")
        planner_kwargs[key] = check_value(value, planner_params[key], file, f"expert.planner_kwargs.{key}")
    callback_kwargs = {}
    for key, value in raw.items():
        if key in ("planner", "planner_kwargs"):
            continue
        if key == "uncertainty_threshold":
            if not (value == "adaptive" or (is_number(value) and value >= 0)):
                raise ConfigError(
                    f"{file}: 'expert.uncertainty_threshold' must be 'adaptive' or a number >= 0, got {value!r}."
                )
            callback_kwargs[key] = value
            continue
        callback_kwargs[key] = check_value(value, callback_params[key], file, f"expert.{key}")
    rate = callback_kwargs.get("target_query_rate", 0.1)
    if not 0.0 < rate <= 1.0 or not math.isfinite(rate):
        raise ConfigError(f"{file}: 'expert.target_query_rate' must be in (0, 1], got {rate}.")
    return ExpertSettings(planner=planner, planner_kwargs=planner_kwargs, callback_kwargs=callback_kwargs)


def save_config(config: ExperimentConfig, path: str | os.PathLike[str]) -> None:
    """Write a config as YAML (the copy each run keeps in its folder).

    :param config: the config.
    :param path: the file.
    """
    write_yaml(config.to_dict(), path)


def __getattr__(name: str) -> Any:
    # Suites moved to sb3_qmix.experiments.suite, which imports this module. The old names still resolve (on
    # first use, so that this module imports nothing back), with a warning naming the new home.
    if name in ("Suite", "load_suite", "SUITE_KEYS", "EXPERIMENT_KEYS"):
        import importlib
        import warnings

        warnings.warn(
            f"sb3_qmix.experiments.config.{name} moved: import it from sb3_qmix.experiments.suite (or sb3_qmix.experiments).",
            DeprecationWarning,
            stacklevel=2,
        )
        return getattr(importlib.import_module("sb3_qmix.experiments.suite"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
