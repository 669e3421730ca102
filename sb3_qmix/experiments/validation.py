"""The checks behind every config error: unknown keys with a "did you mean", types read off signatures.

Each check raises :class:`ConfigError` with the file, the dotted key, what was expected and what
was found. The allowed keys of a block come from the real signatures (``QMIX.__init__``, the
policy, the planner, ...) through :func:`signature_params`, and a value's expected type from the
parameter's default (or, for a ``None`` default, its annotation).
"""

from __future__ import annotations

import inspect
from collections.abc import Mapping
from typing import Any


class ConfigError(ValueError):
    """A config or suite file is invalid; the message names the file, the key and the fix.

    :param message: the message.
    :param key: the dotted key it is about (e.g. ``algorithm.gamma``), when there is one.
    """

    def __init__(self, message: str, key: str | None = None) -> None:
        super().__init__(message)
        self.key = key


def did_you_mean(key: str, allowed: list[str]) -> str:
    """:return: ``" Did you mean 'x'?"`` for the closest allowed key (equal up to case first: ``n`` -> ``N``), or ``""``."""
    from sb3_qmix.envs.suggest import nearest  # imported when an error is being written

    close = nearest(str(key), [str(a) for a in allowed])
    return f" Did you mean {close!r}?" if close else ""


def unknown_key(file: str, where: str, key: str, allowed: list[str], hint: str = "", suggest: bool = True) -> ConfigError:
    """:return: the error for ``key`` under ``where``: the closest match (``suggest``), ``hint``, the allowed keys."""
    path = f"{where}.{key}" if where else key
    guess = did_you_mean(key, allowed) if suggest else ""
    return ConfigError(
        f"{file}: unknown key {path!r}.{guess}{hint} Allowed keys"
        f"{' under ' + repr(where) if where else ''}: {', '.join(sorted(allowed))}.",
        key=path,
    )


def check_keys(
    data: Mapping[str, Any], allowed: list[str], file: str, where: str, hints: Mapping[str, str] | None = None
) -> None:
    """Raise :func:`unknown_key` for the first key of ``data`` not in ``allowed`` (with its hint, if any)."""
    for key in data:
        if key not in allowed:
            hint = (hints or {}).get(key, "")
            raise unknown_key(file, where, str(key), allowed, f" {hint}" if hint else "", suggest=not hint)


def mapping(value: Any, file: str, where: str) -> dict[str, Any]:
    """:return: ``value`` as a dict (``None``: empty).  :raises ConfigError: if it is not a mapping."""
    if value is None:
        return {}
    if not isinstance(value, Mapping):
        raise ConfigError(
            f"{file}: {where!r} must be a mapping (key: value lines), got {type(value).__name__} {value!r}.", key=where
        )
    return dict(value)


def is_int(value: Any) -> bool:
    """:return: whether ``value`` is an int (not a bool)."""
    return isinstance(value, int) and not isinstance(value, bool)


def is_number(value: Any) -> bool:
    """:return: whether ``value`` is an int or a float (not a bool)."""
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def as_int(value: Any, file: str, where: str, minimum: int | None = None) -> int:
    """:return: ``value`` as an int (``1e5`` reads as a float).  :raises ConfigError: if it is not one, or < ``minimum``."""
    if isinstance(value, float) and value.is_integer():
        value = int(value)
    if not is_int(value):
        raise ConfigError(f"{file}: {where!r} must be an integer, got {value!r}.", key=where)
    if minimum is not None and value < minimum:
        raise ConfigError(f"{file}: {where!r} must be >= {minimum}, got {value}.", key=where)
    return int(value)


def signature_params(fn: Any, excluded: set[str]) -> dict[str, inspect.Parameter]:
    """:return: the named parameters of ``fn`` (no ``*args`` / ``**kwargs``), without ``excluded``."""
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


def check_value(value: Any, param: inspect.Parameter, file: str, where: str) -> Any:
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
        if not (is_int(value) or isinstance(value, list)):
            raise ConfigError(f"{file}: {where!r} must be a number or a list, got {value!r}.", key=where)
    elif (is_int(default) and "float" not in ann) or (default is None and first == "int"):
        return as_int(value, file, where)
    elif isinstance(default, float) or is_int(default) or (default is None and first == "float"):
        if not is_number(value):
            raise ConfigError(f"{file}: {where!r} must be a number, got {value!r}.", key=where)
    elif (isinstance(default, str) and ann == "str") or (default is None and first == "str"):
        if not isinstance(value, str):
            raise ConfigError(f"{file}: {where!r} must be a string, got {value!r}.", key=where)
    elif default is None and first.startswith(("dict", "Mapping")) and not isinstance(value, Mapping):
        raise ConfigError(f"{file}: {where!r} must be a mapping (key: value), got {value!r}.", key=where)
    return value


#: the keys of a linear schedule in YAML (SB3's ``LinearSchedule(start, end, end_fraction)``)
LINEAR_SCHEDULE_KEYS = ["start", "end", "end_fraction"]


def check_linear_schedule(value: Mapping[str, Any], file: str, where: str) -> dict[str, float]:
    """Check ``{start: 2e-3, end: 2e-5, end_fraction: 1.0}``: a value going linearly from ``start`` to ``end``
    over the first ``end_fraction`` of the run (1.0 when left out), then held.

    :return: the schedule with every key filled in.
    :raises ConfigError: for an unknown or missing key, a value that is not a number, or an ``end_fraction``
        outside ``(0, 1]``.
    """
    check_keys(value, LINEAR_SCHEDULE_KEYS, file, where)
    missing = [key for key in ("start", "end") if key not in value]
    if missing:
        raise ConfigError(
            f"{file}: {where!r} is a linear schedule and needs {' and '.join(map(repr, missing))}. "
            f"Fix: e.g. '{where.rsplit('.', 1)[-1]}: {{start: 2.0e-3, end: 2.0e-5}}', or a number for a constant.",
            key=where,
        )
    out = dict(value)
    out.setdefault("end_fraction", 1.0)
    for key, number in out.items():
        if not is_number(number) or number < 0:
            raise ConfigError(f"{file}: '{where}.{key}' must be a number >= 0, got {number!r}.", key=f"{where}.{key}")
        out[key] = float(number)
    if not 0.0 < out["end_fraction"] <= 1.0:
        raise ConfigError(
            f"{file}: '{where}.end_fraction' must be in (0, 1] (the share of the run the decay takes), "
            f"got {out['end_fraction']!r}.",
            key=f"{where}.end_fraction",
        )
    return out


def check_choice(value: Any, choices: tuple[str, ...] | list[str], file: str, where: str) -> None:
    """:raises ConfigError: if ``value`` is not one of ``choices`` (with the closest one)."""
    if value not in choices:
        raise ConfigError(
            f"{file}: {where!r} must be one of {', '.join(map(str, choices))}, got {value!r}."
            + (did_you_mean(str(value), list(choices)) if isinstance(value, str) else ""),
            key=where,
        )
