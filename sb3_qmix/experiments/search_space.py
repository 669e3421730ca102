"""The search space of ``sb3-qmix tune``: a ``tune`` block in the experiment config, validated with it.

The block's dataclasses (:class:`~sb3_qmix.experiments.settings.TuneSettings`,
:class:`~sb3_qmix.experiments.settings.Param`) live with the other blocks' in
:mod:`~sb3_qmix.experiments.settings`; this module reads and checks the block.

.. code-block:: yaml

    tune:
      search_space:                # dotted config keys -> a range or a list of choices
        algorithm.learning_rate: {low: 1e-4, high: 1e-2, log: true}   # a float (low and high floats)
        algorithm.batch_size: [16, 32, 64]                           # one of these
        policy_kwargs.embed_dim: {low: 16, high: 64, step: 16}       # an int (low, high, step ints)
      sampler: tpe                 # tpe | random
      seed: 0                      # the sampler's seed (null: a fresh one each study)
      pruner: median               # median | none: prune trials whose evaluation curve is below the median
      n_startup_trials: 5          # trials sampled at random and never pruned, before TPE and pruning start
      n_warmup_steps: null         # env steps before a trial can be pruned (null: a third of total_timesteps)

Each key of ``search_space`` is a config key written with dots, as ``sb3-qmix train --set``
takes them. It is checked by validating the config with each of its values in place (both ends
of a range, every choice), so a misspelt key fails on load with the config's own message: the
key, the allowed keys and the closest one. A range is ``{low, high}`` with optional ``log``,
``step`` and ``type`` (``int`` or ``float``; by default ``int`` when ``low``, ``high`` and ``step``
are integers); a list is a set of choices (numbers, strings, booleans or null).
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Mapping
from typing import Any

from sb3_qmix.experiments.settings import Param, TuneSettings
from sb3_qmix.experiments.validation import ConfigError, as_int, check_choice, check_keys, is_int, is_number, mapping

#: checks config data as a whole (``config_from_dict``, passed in by the config module: no import back to it)
Validate = Callable[[Mapping[str, Any], str], Any]

TUNE_KEYS = {
    "search_space": "dotted config keys -> {low, high[, log, step, type]} or a list of choices",
    "sampler": "tpe | random",
    "seed": "the sampler's seed (null: a fresh one)",
    "pruner": "median | none",
    "n_startup_trials": "random trials before TPE starts and before any trial is pruned",
    "n_warmup_steps": "env steps before a trial can be pruned (null: a third of total_timesteps)",
}
RANGE_KEYS = ("low", "high", "log", "step", "type")
SAMPLERS = ("tpe", "random")
PRUNERS = ("median", "none")
# Keys a trial cannot change: they name or locate the config, or would nest a study in a trial.
_NOT_TUNABLE = ("base", "name", "description", "tune")


def set_dotted(data: dict[str, Any], dotted: str, value: Any) -> None:
    """Set ``data[a][b][c] = value`` for ``dotted = "a.b.c"``, making (or replacing) mappings on the way.

    :param data: config data, changed in place.
    :param dotted: the key.
    :param value: the value.
    """
    keys = dotted.split(".")
    node = data
    for key in keys[:-1]:
        if not isinstance(node.get(key), dict):
            node[key] = {}
        node = node[key]
    node[keys[-1]] = value


def apply_params(data: Mapping[str, Any], params: Mapping[str, Any]) -> dict[str, Any]:
    """:return: a copy of config ``data`` with each dotted key of ``params`` set, and no ``tune`` block."""
    out = copy.deepcopy({k: v for k, v in data.items() if k != "tune"})
    for key, value in params.items():
        set_dotted(out, key, value)
    return out


def _param(key: str, spec: Any, file: str) -> Param:
    where = f"tune.search_space.{key}"
    if isinstance(spec, list):
        if not spec or not all(v is None or isinstance(v, (bool, int, float, str)) for v in spec):
            raise ConfigError(
                f"{file}: {where!r} must list one or more choices, each a number, a string, true/false or null "
                f"(what Optuna's suggest_categorical takes), got {spec!r}.",
                key=where,
            )
        return Param(key, "categorical", choices=list(spec))
    if not isinstance(spec, Mapping):
        raise ConfigError(
            f"{file}: {where!r} must be a range {{low: A, high: B}} (optional log, step, type) or a list of choices, "
            f"got {spec!r}.",
            key=where,
        )
    check_keys(spec, list(RANGE_KEYS), file, where)
    low, high, step = spec.get("low"), spec.get("high"), spec.get("step")
    if not is_number(low) or not is_number(high):
        raise ConfigError(f"{file}: {where!r} needs numbers 'low' and 'high', got {low!r} and {high!r}.", key=where)
    if not low < high:
        raise ConfigError(f"{file}: {where!r}: 'low' must be below 'high', got {low} and {high}.", key=where)
    log = spec.get("log", False)
    if not isinstance(log, bool):
        raise ConfigError(f"{file}: '{where}.log' must be true or false, got {log!r}.", key=f"{where}.log")
    if step is not None and (not is_number(step) or step <= 0):
        raise ConfigError(f"{file}: '{where}.step' must be a number > 0, got {step!r}.", key=f"{where}.step")
    kind = spec.get("type")
    if kind is None:
        kind = "int" if is_int(low) and is_int(high) and (step is None or is_int(step)) else "float"
    check_choice(kind, ("int", "float"), file, f"{where}.type")
    if kind == "int":
        low, high = as_int(low, file, f"{where}.low"), as_int(high, file, f"{where}.high")
        step = None if step is None else as_int(step, file, f"{where}.step", minimum=1)
    if log and low <= 0:
        raise ConfigError(f"{file}: {where!r}: a log range needs 'low' > 0, got {low}.", key=where)
    if log and step not in (None, 1):
        raise ConfigError(f"{file}: {where!r}: Optuna samples a log range without a 'step'; drop one of them.", key=where)
    return Param(key, kind, low=low, high=high, log=log, step=step)


def _check_key_fits(param: Param, data: Mapping[str, Any], file: str, validate: Validate) -> None:
    """Validate the config with each end of the range (or each choice) in place of the key."""
    root = param.key.split(".")[0]
    if root in _NOT_TUNABLE or not all(param.key.split(".")):
        raise ConfigError(
            f"{file}: 'tune.search_space' cannot vary {param.key!r}. Fix: name a config key with dots, "
            "e.g. algorithm.learning_rate or policy_kwargs.embed_dim.",
            key=f"tune.search_space.{param.key}",
        )
    values = param.choices if param.kind == "categorical" else [param.low, param.high]
    for value in values or []:
        try:
            validate(apply_params(data, {param.key: value}), file)
        except ConfigError as exc:
            message = str(exc).removeprefix(f"{file}: ")
            raise ConfigError(
                f"{file}: in 'tune.search_space' ({param.key}: {value!r}): {message}", key=f"tune.search_space.{param.key}"
            ) from None


def tune_settings(raw: Any, data: Mapping[str, Any], file: str, validate: Validate) -> TuneSettings:
    """Validate a ``tune`` block against the config it is part of.

    :param raw: the block's data.
    :param data: the rest of the config (``base`` resolved), which each search-space key must fit.
    :param file: how errors name the config.
    :param validate: ``validate(data, file)`` checks a whole config
        (:func:`~sb3_qmix.experiments.config.config_from_dict`, which passes itself).
    :return: the settings.
    :raises ConfigError: on an unknown key (with the closest one), a bad range or choice, or a
        search-space key that the config does not take.
    """
    raw = mapping(raw, file, "tune")
    check_keys(raw, list(TUNE_KEYS), file, "tune")
    space = mapping(raw.get("search_space"), file, "tune.search_space")
    if not space:
        raise ConfigError(
            f"{file}: 'tune.search_space' must map one or more dotted config keys to a range or a list of choices, "
            "e.g. {algorithm.learning_rate: {low: 1e-4, high: 1e-2, log: true}}.",
            key="tune.search_space",
        )
    settings = TuneSettings()
    for key, spec in space.items():
        param = _param(str(key), spec, file)
        _check_key_fits(param, data, file, validate)
        settings.search_space[str(key)] = param
    settings.sampler = raw.get("sampler", settings.sampler)
    check_choice(settings.sampler, SAMPLERS, file, "tune.sampler")
    settings.pruner = raw.get("pruner", settings.pruner)
    check_choice(settings.pruner, PRUNERS, file, "tune.pruner")
    seed = raw.get("seed", settings.seed)
    settings.seed = None if seed is None else as_int(seed, file, "tune.seed", minimum=0)
    startup = raw.get("n_startup_trials", settings.n_startup_trials)
    settings.n_startup_trials = as_int(startup, file, "tune.n_startup_trials", minimum=0)
    if raw.get("n_warmup_steps") is not None:
        settings.n_warmup_steps = as_int(raw["n_warmup_steps"], file, "tune.n_warmup_steps", minimum=0)
    return settings
