"""Experiment configs and suites: YAML files, validated on load.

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
    expert:                        # optional: an ExpertExplorationCallback
      planner: astar               # astar | hungarian | random | llm | openai
      planner_kwargs: {}           # keyword arguments of the planner class
      target_query_rate: 0.1       # ... and of ExpertExplorationCallback
    eval: {freq: 5000, episodes: 20, final_episodes: 100, seed: 10000}
    checkpoint: {freq: 20000, replay_buffer: true}

Keys are checked against the real signatures (``QMIX.__init__``, the policy and its agent
network, ``ExpertExplorationCallback.__init__``, the planner class, the env factory), so a
typo fails on load with the file, the key, the allowed values and a "did you mean".

A suite lists experiments for ``sb3-qmix benchmark``:

.. code-block:: yaml

    seeds: 5                       # a count (seeds 0..4) or a list
    experiments:
      - config: exp2_qmix_attn.yaml            # relative to the suite file
      - name: qmix_attn_n5
        config: exp2_qmix_attn.yaml
        overrides: {env_kwargs: {N: 5}}        # merged into the config (dicts key by key)
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
import inspect
import math
import os
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

#: the built-in config of ``sb3-qmix train`` without CONFIG (shipped as package data)
DEFAULT_CONFIG = Path(__file__).with_name("default.yaml")

#: expert planner names and the classes they build (module path, class name)
PLANNERS: dict[str, tuple[str, str]] = {
    "astar": ("sb3_qmix.planners.astar", "AStarPlanner"),
    "hungarian": ("sb3_qmix.planners.greedy", "HungarianPlanner"),
    "random": ("sb3_qmix.planners.random", "RandomPlanner"),
    "llm": ("sb3_qmix.planners.llm", "LLMPlanner"),
    "openai": ("sb3_qmix.planners.server", "OpenAIPlanner"),
}
POLICIES = ("AttnPolicy", "MlpPolicy", "RnnPolicy")  # QMIX.policy_aliases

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
}
# QMIX arguments that are top-level keys or set by the tools (tensorboard_log, verbose, seed).
_ALGORITHM_ELSEWHERE = {"env_kwargs", "n_envs", "vectorized", "policy_kwargs", "seed", "policy"}
_ALGORITHM_EXCLUDED = {"self", "env", "tensorboard_log", "verbose", "_init_setup_model"} | _ALGORITHM_ELSEWHERE
# ExpertExplorationCallback arguments a YAML file cannot express (callables, in-memory lists).
_EXPERT_EXCLUDED = {"self", "planner", "query_schedule", "recorder", "record"}
# Policy arguments the algorithm passes itself.
_POLICY_EXCLUDED = {"self", "observation_space", "action_space", "lr_schedule", "mixer", "obs_dim", "n_agents", "n_actions"}
_PLANNER_EXCLUDED = {"self"}


class ConfigError(ValueError):
    """A config or suite file is invalid; the message names the file, the key and the fix.

    :param message: the message.
    :param key: the dotted key it is about (e.g. ``algorithm.gamma``), when there is one.
    """

    def __init__(self, message: str, key: str | None = None) -> None:
        super().__init__(message)
        self.key = key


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
    """

    freq: int = 25_000
    replay_buffer: bool = True


@dataclass
class ExpertSettings:
    """An expert planner and the :class:`~sb3_qmix.common.callbacks.ExpertExplorationCallback` around it.

    :param planner: one of :data:`PLANNERS` (``astar``, ``hungarian``, ``random``, ``llm``, ``openai``).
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
    description: str = ""
    source: str | None = None

    def to_dict(self) -> dict[str, Any]:
        """:return: the config as plain YAML-ready data (what :func:`config_from_dict` reads back)."""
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
        if "train_freq" in kwargs and isinstance(kwargs["train_freq"], list):
            kwargs["train_freq"] = tuple(kwargs["train_freq"])  # SB3 takes (n, "episode") as a tuple
        policy_kwargs = dict(self.policy_kwargs)
        if isinstance(policy_kwargs.get("optimizer_class"), str):
            policy_kwargs["optimizer_class"] = _optimizer_class(policy_kwargs["optimizer_class"])
        kwargs.update(
            env_kwargs=dict(self.env_kwargs) or None,
            n_envs=self.n_envs,
            vectorized=self.vectorized,
            policy_kwargs=policy_kwargs,
            seed=self.seed,
        )
        return kwargs


def _plain(value: Any) -> Any:
    """Tuples to lists, recursively (PyYAML's safe_dump writes no tuples)."""
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


def _optimizer_class(name: str) -> Any:
    import torch

    short = name.rsplit(".", 1)[-1]
    optimizer = getattr(torch.optim, short, None)
    if not (isinstance(optimizer, type) and issubclass(optimizer, torch.optim.Optimizer)):
        raise ConfigError(
            f"policy_kwargs.optimizer_class: {name!r} is not a torch.optim optimizer. Fix: e.g. 'Adam' or 'RMSprop'."
        )
    return optimizer


# ---------------------------------------------------------------------------------------------
# YAML
# ---------------------------------------------------------------------------------------------


def _yaml() -> Any:
    try:
        import yaml
    except ImportError:  # pragma: no cover - pyyaml comes with the experiments extra
        raise ImportError("Reading experiment configs needs PyYAML. Fix: pip install 'sb3_qmix[experiments]'.") from None
    return yaml


def _loader() -> Any:
    """A SafeLoader that also reads ``1e-3`` and ``5e4`` as floats (YAML 1.1 wants ``1.0e-3``)."""
    yaml = _yaml()

    Loader: Any = type("Loader", (yaml.SafeLoader,), {})
    Loader.add_implicit_resolver(
        "tag:yaml.org,2002:float",
        re.compile(r"^[-+]?(?:[0-9][0-9_]*)(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"),
        list("-+0123456789"),
    )
    return Loader


def read_yaml(path: str | os.PathLike[str]) -> Any:
    """Parse a YAML file (``1e-3`` is a float, ``100_000`` an int).

    :param path: the file.
    :return: its data.
    :raises ConfigError: if the file is missing or not valid YAML.
    """
    yaml = _yaml()
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: no such file.")
    try:
        with open(path, encoding="utf-8") as f:
            return yaml.load(f, Loader=_loader())  # noqa: S506 (a SafeLoader subclass)
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML: {exc}") from None


def parse_value(text: str) -> Any:
    """Parse one ``--set key=value`` value as YAML (``5e-4`` -> float, ``[1, episode]`` -> list, ``abc`` -> str).

    :param text: the value.
    :return: the parsed value.
    """
    return _yaml().load(text, Loader=_loader())  # noqa: S506


def write_yaml(data: Any, path: str | os.PathLike[str]) -> None:
    """Write data as YAML (key order kept).

    :param data: plain data (dicts, lists, scalars).
    :param path: the file.
    """
    with open(path, "w", encoding="utf-8") as f:
        _yaml().safe_dump(_plain(data), f, sort_keys=False)


# ---------------------------------------------------------------------------------------------
# validation helpers
# ---------------------------------------------------------------------------------------------


def _did_you_mean(key: str, allowed: list[str]) -> str:
    close = difflib.get_close_matches(key, allowed, n=1, cutoff=0.6)
    return f" Did you mean {close[0]!r}?" if close else ""


def _unknown_key(file: str, where: str, key: str, allowed: list[str], hint: str = "", suggest: bool = True) -> ConfigError:
    path = f"{where}.{key}" if where else key
    guess = _did_you_mean(key, allowed) if suggest else ""
    return ConfigError(
        f"{file}: unknown key {path!r}.{guess}{hint} Allowed keys"
        f"{' under ' + repr(where) if where else ''}: {', '.join(sorted(allowed))}.",
        key=path,
    )


def _check_keys(
    data: Mapping[str, Any], allowed: list[str], file: str, where: str, hints: Mapping[str, str] | None = None
) -> None:
    for key in data:
        if key not in allowed:
            hint = (hints or {}).get(key, "")
            raise _unknown_key(file, where, str(key), allowed, f" {hint}" if hint else "", suggest=not hint)


def _mapping(value: Any, file: str, where: str) -> dict[str, Any]:
    if value is None:
        return {}
    if not isinstance(value, Mapping):
        raise ConfigError(
            f"{file}: {where!r} must be a mapping (key: value lines), got {type(value).__name__} {value!r}.", key=where
        )
    return dict(value)


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _as_int(value: Any, file: str, where: str, minimum: int | None = None) -> int:
    if isinstance(value, float) and value.is_integer():
        value = int(value)  # 1e5 reads as a float
    if not _is_int(value):
        raise ConfigError(f"{file}: {where!r} must be an integer, got {value!r}.", key=where)
    if minimum is not None and value < minimum:
        raise ConfigError(f"{file}: {where!r} must be >= {minimum}, got {value}.", key=where)
    return int(value)


def _signature_params(fn: Any, excluded: set[str]) -> dict[str, inspect.Parameter]:
    params = inspect.signature(fn).parameters
    return {
        name: p
        for name, p in params.items()
        if name not in excluded and p.kind not in (inspect.Parameter.VAR_POSITIONAL, inspect.Parameter.VAR_KEYWORD)
    }


def _annotation(param: inspect.Parameter) -> str:
    ann = param.annotation
    if ann is inspect.Parameter.empty:
        return ""
    return ann if isinstance(ann, str) else getattr(ann, "__name__", str(ann))


def _check_value(value: Any, param: inspect.Parameter, file: str, where: str) -> Any:
    """Check a value's type against the parameter's default (or, for a ``None`` default, its annotation).

    :return: the value, with integral floats (``1e5``) made ints where an int is expected.
    """
    default, ann = param.default, _annotation(param)
    first = ann.split("|")[0].strip()  # 'int | None' -> 'int'
    if value is None:
        if default is None or "None" in ann or default is inspect.Parameter.empty and not ann:
            return None
        raise ConfigError(f"{file}: {where!r} cannot be null (default {default!r}).", key=where)
    if isinstance(default, bool) or (default is None and first == "bool"):
        if not isinstance(value, bool):
            raise ConfigError(f"{file}: {where!r} must be true or false, got {value!r}.", key=where)
    elif isinstance(default, tuple):
        if not (_is_int(value) or isinstance(value, list)):
            raise ConfigError(f"{file}: {where!r} must be a number or a list, got {value!r}.", key=where)
    elif (_is_int(default) and "float" not in ann) or (default is None and first == "int"):
        return _as_int(value, file, where)
    elif isinstance(default, float) or _is_int(default) or (default is None and first == "float"):
        if not _is_number(value):
            raise ConfigError(f"{file}: {where!r} must be a number, got {value!r}.", key=where)
    elif (isinstance(default, str) and ann == "str") or (default is None and first == "str"):
        if not isinstance(value, str):
            raise ConfigError(f"{file}: {where!r} must be a string, got {value!r}.", key=where)
    elif default is None and first.startswith(("dict", "Mapping")) and not isinstance(value, Mapping):
        raise ConfigError(f"{file}: {where!r} must be a mapping (key: value), got {value!r}.", key=where)
    return value


def _check_choice(value: Any, choices: tuple[str, ...] | list[str], file: str, where: str) -> None:
    if value not in choices:
        raise ConfigError(
            f"{file}: {where!r} must be one of {', '.join(map(str, choices))}, got {value!r}."
            + (_did_you_mean(str(value), list(choices)) if isinstance(value, str) else ""),
            key=where,
        )


def _env_names() -> list[str]:
    from sb3_qmix.envs.make import BUILTIN_ENVS
    from sb3_qmix.envs.mpe2_versions import SIMPLE_SPREAD_NAMES, mpe2_names

    return sorted(BUILTIN_ENVS) + sorted({*mpe2_names(), *SIMPLE_SPREAD_NAMES})  # both mpe2 lines' simple_spread


def _env_params(env: str) -> dict[str, inspect.Parameter] | None:
    """Keyword arguments the env factory takes (``None``: unknown, e.g. a ``**kwargs`` factory)."""
    import importlib

    from sb3_qmix.envs.make import env_factory

    factory = env_factory(env)
    params = _signature_params(factory, {"self"})
    if params or not any(p.kind == inspect.Parameter.VAR_KEYWORD for p in inspect.signature(factory).parameters.values()):
        return params
    raw = getattr(importlib.import_module(factory.__module__), "raw_env", None)  # mpe2: parallel_env(**kwargs) -> raw_env
    return _signature_params(raw, {"self"}) if raw is not None else None


def _policy_params(policy: str) -> dict[str, inspect.Parameter]:
    from sb3_qmix.qmix import QMIX

    cls = QMIX.policy_aliases[policy]
    params: dict[str, inspect.Parameter] = {}
    for klass in cls.__mro__:
        if "__init__" in vars(klass) and klass.__module__.startswith("sb3_qmix"):
            for name, p in _signature_params(vars(klass)["__init__"], _POLICY_EXCLUDED).items():
                params.setdefault(name, p)
    agent_class = getattr(cls, "agent_class", None)
    if agent_class is not None:
        for name, p in _signature_params(agent_class.__init__, _POLICY_EXCLUDED).items():
            params.setdefault(name, p)
    params.pop("agent_kwargs", None)
    return params


# ---------------------------------------------------------------------------------------------
# experiment configs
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

    algorithm_keys = set(_signature_params(QMIX.__init__, _ALGORITHM_EXCLUDED))
    hints = {key: f"{key!r} is a QMIX argument: put it under 'algorithm:'." for key in algorithm_keys}
    _check_keys(data, list(TOP_LEVEL_KEYS), file, "", hints)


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
        overrides = _mapping(overrides, source, "overrides")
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


def config_from_dict(data: Mapping[str, Any], file: str = "<config>") -> ExperimentConfig:
    """Validate config data (a parsed YAML file, its ``base`` already merged).

    :param data: the data.
    :param file: how errors name its origin.
    :return: the config.
    :raises ConfigError: on an unknown key, a value of the wrong type or an unknown choice.
    """
    from sb3_qmix.qmix import QMIX

    data = _mapping(data, file, "config")
    _check_top_keys(data, file)
    if "base" in data:
        raise ConfigError(f"{file}: 'base' must be resolved before validation. Fix: use load_config(path).")
    config = ExperimentConfig()

    # env and its kwargs
    env = data.get("env", config.env)
    if not isinstance(env, str):
        raise ConfigError(f"{file}: 'env' must be a string, got {env!r}.")
    if ":" not in env:
        _check_choice(env, _env_names(), file, "env")
    config.env = env
    config.env_kwargs = _mapping(data.get("env_kwargs"), file, "env_kwargs")
    config.n_envs = None if data.get("n_envs") is None else _as_int(data["n_envs"], file, "n_envs", minimum=1)
    vectorized = data.get("vectorized")
    if vectorized is not None and not isinstance(vectorized, bool):
        raise ConfigError(f"{file}: 'vectorized' must be true, false or null, got {vectorized!r}.")
    config.vectorized = vectorized
    from sb3_qmix.envs.mpe2_versions import is_simple_spread

    uses_vec = vectorized if vectorized is not None else is_simple_spread(env)
    if uses_vec and not is_simple_spread(env):
        raise ConfigError(f"{file}: 'vectorized: true' is only available for env simple_spread_v3 / v4, got {env!r}.")
    try:
        env_params = _env_params(env)
    except ValueError as exc:
        raise ConfigError(f"{file}: 'env': {exc}") from None
    if uses_vec:
        from sb3_qmix.envs.vec_simple_spread import VecSimpleSpread

        vec_params = _signature_params(VecSimpleSpread.__init__, {"self", "n_envs", "reward_aggregation", "seed"})
        allowed_env = sorted([*vec_params, "continuous_actions"])
        for key in config.env_kwargs:
            if key not in allowed_env:
                raise _unknown_key(
                    file, "env_kwargs", key, allowed_env,
                    " (the batched VecSimpleSpread takes fewer keyword arguments than mpe2; set 'vectorized: false' "
                    "to step mpe2's env with them)",
                )  # fmt: skip
    if env_params is not None:
        for key, value in config.env_kwargs.items():
            if key not in env_params:
                raise _unknown_key(file, "env_kwargs", key, list(env_params))
            config.env_kwargs[key] = _check_value(value, env_params[key], file, f"env_kwargs.{key}")

    # policy
    policy = data.get("policy", config.policy)
    _check_choice(policy, POLICIES, file, "policy")
    config.policy = policy
    config.policy_kwargs = _mapping(data.get("policy_kwargs"), file, "policy_kwargs")
    policy_params = _policy_params(policy)
    for key, value in config.policy_kwargs.items():
        if key not in policy_params:
            others = [p for p in POLICIES if p != policy and key in _policy_params(p)]
            hint = f" {key!r} is an argument of {' / '.join(others)}, not of {policy}." if others else ""
            raise _unknown_key(file, "policy_kwargs", key, list(policy_params), hint, suggest=not others)
        if key != "optimizer_class":
            config.policy_kwargs[key] = _check_value(value, policy_params[key], file, f"policy_kwargs.{key}")
    if "rnn_type" in config.policy_kwargs:
        _check_choice(config.policy_kwargs["rnn_type"], ("gru", "lstm"), file, "policy_kwargs.rnn_type")
    if isinstance(config.policy_kwargs.get("optimizer_class"), str):
        _optimizer_class(config.policy_kwargs["optimizer_class"])

    config.total_timesteps = _as_int(data.get("total_timesteps", config.total_timesteps), file, "total_timesteps", 1)
    config.seed = _as_int(data.get("seed", config.seed), file, "seed", 0)
    if "name" in data:
        if not isinstance(data["name"], str) or not re.fullmatch(r"[\w.\-]+", data["name"]):
            raise ConfigError(
                f"{file}: 'name' must be a non-empty string of letters, digits, '_', '-', '.', got {data['name']!r}."
            )
        config.name = data["name"]
    config.description = str(data.get("description") or "")

    # algorithm: QMIX keyword arguments
    algorithm = _mapping(data.get("algorithm"), file, "algorithm")
    qmix_params = _signature_params(QMIX.__init__, _ALGORITHM_EXCLUDED)
    hints = {key: f"{key!r} is a top-level key, not an 'algorithm' one." for key in _ALGORITHM_ELSEWHERE}
    hints.update(tensorboard_log="The tools set tensorboard_log (train: --log-dir; benchmark: each run's folder).")
    for key, value in algorithm.items():
        if key not in qmix_params:
            raise _unknown_key(
                file, "algorithm", key, list(qmix_params), f" {hints.get(key, '')}".rstrip(), suggest=key not in hints
            )
        algorithm[key] = _check_value(value, qmix_params[key], file, f"algorithm.{key}")
    if "mixer" in algorithm:
        _check_choice(algorithm["mixer"], ("qmix", "vdn"), file, "algorithm.mixer")
    if isinstance(algorithm.get("train_freq"), list):
        tf = algorithm["train_freq"]
        if len(tf) != 2 or not _is_int(tf[0]) or tf[1] not in ("step", "episode"):
            raise ConfigError(f"{file}: 'algorithm.train_freq' must be an integer or [n, step|episode], got {tf!r}.")
    config.algorithm = algorithm

    # expert
    if data.get("expert") is not None:
        config.expert = _expert_settings(_mapping(data["expert"], file, "expert"), file)
        ensemble = algorithm.get("ensemble_size", qmix_params["ensemble_size"].default)
        if ensemble < 2:
            raise ConfigError(
                f"{file}: an 'expert' needs the model's uncertainty from a mixer ensemble, but algorithm.ensemble_size "
                f"is {ensemble}. Fix: set 'algorithm: {{ensemble_size: 5}}' (any size >= 2)."
            )

    # eval and checkpoint
    config.eval = _settings(EvalSettings, data.get("eval"), file, "eval")
    config.checkpoint = _settings(CheckpointSettings, data.get("checkpoint"), file, "checkpoint")
    return config


def _settings(cls: type, value: Any, file: str, where: str) -> Any:
    raw = _mapping(value, file, where)
    params = _signature_params(cls, {"self"})
    _check_keys(raw, list(params), file, where)
    out = {}
    for key, item in raw.items():
        out[key] = _check_value(item, params[key], file, f"{where}.{key}")
        if _is_int(out[key]) and out[key] < 0 and key != "seed":
            raise ConfigError(f"{file}: '{where}.{key}' must be >= 0, got {out[key]}.")
    settings = cls(**out)
    if isinstance(settings, EvalSettings) and (settings.episodes < 1 or settings.final_episodes < 1):
        raise ConfigError(f"{file}: 'eval.episodes' and 'eval.final_episodes' must be >= 1.")
    return settings


def _expert_settings(raw: dict[str, Any], file: str) -> ExpertSettings:
    from sb3_qmix.common.callbacks import ExpertExplorationCallback

    callback_params = _signature_params(ExpertExplorationCallback.__init__, _EXPERT_EXCLUDED)
    allowed = ["planner", "planner_kwargs", *callback_params]
    hints = {
        "query_schedule": "A YAML file cannot hold a function; use ExpertExplorationCallback in Python for a schedule.",
        "recorder": "A YAML file cannot hold a function; use record_path to write expert steps to a JSONL file.",
        "record": "Use record_path: a file survives the run, an in-memory list does not.",
    }
    _check_keys(raw, allowed, file, "expert", hints)
    planner = raw.get("planner", "astar")
    _check_choice(planner, list(PLANNERS), file, "expert.planner")
    planner_kwargs = _mapping(raw.get("planner_kwargs"), file, "expert.planner_kwargs")
    import importlib

    module, cls_name = PLANNERS[planner]
    planner_cls = getattr(importlib.import_module(module), cls_name)
    planner_params = _signature_params(planner_cls.__init__, _PLANNER_EXCLUDED)
    for key, value in planner_kwargs.items():
        if key not in planner_params:
            raise _unknown_key(file, "expert.planner_kwargs", key, list(planner_params), f" ({cls_name} arguments)")
        planner_kwargs[key] = _check_value(value, planner_params[key], file, f"expert.planner_kwargs.{key}")
    callback_kwargs = {}
    for key, value in raw.items():
        if key in ("planner", "planner_kwargs"):
            continue
        if key == "uncertainty_threshold":
            if not (value == "adaptive" or (_is_number(value) and value >= 0)):
                raise ConfigError(
                    f"{file}: 'expert.uncertainty_threshold' must be 'adaptive' or a number >= 0, got {value!r}."
                )
            callback_kwargs[key] = value
            continue
        callback_kwargs[key] = _check_value(value, callback_params[key], file, f"expert.{key}")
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


# ---------------------------------------------------------------------------------------------
# suites
# ---------------------------------------------------------------------------------------------

SUITE_KEYS = {
    "description": "free text",
    "seeds": "a count N (seeds 0..N-1) or a list of seeds",
    "overrides": "data merged into every experiment's config",
    "experiments": "list of {config, name, overrides}",
}
EXPERIMENT_KEYS = {
    "config": "config file, relative to the suite file",
    "name": "experiment name (default: the config's name)",
    "overrides": "data merged into this experiment's config",
}


@dataclass
class Suite:
    """A validated suite: experiments and seeds.

    :param experiments: the experiments' configs, by name (in file order).
    :param seeds: the seeds every experiment runs.
    :param source: the suite file.
    :param description: free text.
    """

    experiments: dict[str, ExperimentConfig]
    seeds: list[int]
    source: str | None = None
    description: str = ""


def _seeds(value: Any, file: str) -> list[int]:
    if _is_int(value):
        if value < 1:
            raise ConfigError(f"{file}: 'seeds' must be >= 1, got {value}.")
        return list(range(value))
    if isinstance(value, list) and value and all(_is_int(s) and s >= 0 for s in value):
        if len(set(value)) != len(value):
            raise ConfigError(f"{file}: 'seeds' lists a seed twice: {value}.")
        return list(value)
    raise ConfigError(f"{file}: 'seeds' must be a count (e.g. 5) or a list of seeds >= 0 (e.g. [0, 1, 2]), got {value!r}.")


def load_suite(path: str | os.PathLike[str], seeds: int | None = None) -> Suite:
    """Load a suite file and validate every experiment config it lists.

    :param path: the suite YAML.
    :param seeds: a seed count that replaces the suite's ``seeds`` (seeds ``0..seeds-1``).
    :return: the suite.
    :raises ConfigError: naming the file and the bad key (a config's own errors name that config).
    """
    path = Path(path)
    file = str(path)
    data = read_yaml(path)
    if not isinstance(data, Mapping):
        raise ConfigError(f"{file}: a suite must be a mapping with an 'experiments' list, got {type(data).__name__}.")
    _check_keys(data, list(SUITE_KEYS), file, "")
    entries = data.get("experiments")
    if not isinstance(entries, list) or not entries:
        raise ConfigError(f"{file}: 'experiments' must be a non-empty list of {{config: FILE}} entries.")
    seed_list = _seeds(seeds if seeds is not None else data.get("seeds", 1), file)
    common = _mapping(data.get("overrides"), file, "overrides")
    experiments: dict[str, ExperimentConfig] = {}
    for i, entry in enumerate(entries):
        where = f"experiments[{i}]"
        if isinstance(entry, str):
            entry = {"config": entry}
        entry = _mapping(entry, file, where)
        _check_keys(entry, list(EXPERIMENT_KEYS), file, where)
        if not isinstance(entry.get("config"), str):
            raise ConfigError(f"{file}: '{where}.config' must name a config file (relative to the suite file).")
        config_path = path.parent / entry["config"]
        if not config_path.is_file():
            raise ConfigError(f"{file}: '{where}.config': {config_path} does not exist.")
        overrides = merge(common, _mapping(entry.get("overrides"), file, f"{where}.overrides"))
        name = entry.get("name")
        if name is not None and (not isinstance(name, str) or not re.fullmatch(r"[\w.\-]+", name)):
            raise ConfigError(f"{file}: '{where}.name' must be letters, digits, '_', '-', '.', got {name!r}.")
        config = load_config(config_path, overrides or None, name=name, overrides_source=f"{file} ({where}.overrides)")
        if config.name in experiments:
            raise ConfigError(f"{file}: two experiments are named {config.name!r}. Fix: give one a 'name:'.")
        experiments[config.name] = config
    return Suite(experiments=experiments, seeds=seed_list, source=file, description=str(data.get("description") or ""))
