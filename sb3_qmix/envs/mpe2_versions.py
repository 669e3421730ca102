"""mpe2 env names across mpe2 releases: 1.1 ships ``simple_spread_v3``, 1.2 ``simple_spread_v4``.

A name from either line builds the env of the installed mpe2, so configs, the CLI and
``QMIX(env="simple_spread_v3")`` keep working on both. For ``simple_spread`` the two versions
behave the same with this package's settings: 1.2 adds the observation options ``radius`` and
``knn_mode`` (off by default) and, only with ``terminate_on_success=True``, reports success on the
last cycle as termination instead of truncation. For other renamed envs a warning says which
version is used instead.
"""

from __future__ import annotations

import importlib
import pkgutil
import re
import warnings
from types import ModuleType

#: The names simple_spread had in the supported mpe2 lines (1.1: v3, 1.2: v4).
SIMPLE_SPREAD_NAMES = ("simple_spread_v3", "simple_spread_v4")

_VERSION = re.compile(r"^(?P<base>.+)_v(?P<version>\d+)$")


def is_simple_spread(name: object) -> bool:
    """:return: whether ``name`` is simple_spread under any supported mpe2 version."""
    return name in SIMPLE_SPREAD_NAMES


def is_mpe2_shaped(name: str) -> bool:
    """:return: whether ``name`` has the shape of an mpe2 env name (``base_vN``)."""
    return _VERSION.match(name) is not None


def mpe2_import_problem() -> str | None:
    """:return: why ``import mpe2`` fails (the exception, as text), or ``None`` when it imports."""
    try:
        import mpe2  # noqa: F401
    except ImportError as exc:
        return f"{type(exc).__name__}: {exc}"
    return None


def mpe2_names() -> list[str]:
    """:return: the versioned env modules of the installed mpe2 (``[]`` without mpe2)."""
    try:
        import mpe2
    except ImportError:
        return []
    return sorted(m.name for m in pkgutil.iter_modules(mpe2.__path__) if _VERSION.match(m.name))


def _installed(base: str) -> list[str]:
    """The installed mpe2 modules of an unversioned env name (one per mpe2 release)."""
    return [n for n in mpe2_names() if _VERSION.match(n).group("base") == base]  # type: ignore[union-attr]


def resolve_mpe2_name(name: str) -> str | None:
    """The installed mpe2 module for ``name``, also when mpe2 gave the env another version.

    :param name: an mpe2 env name such as ``"simple_spread_v3"`` or ``"simple_spread_v4"``.
    :return: the installed module name, or ``None`` when mpe2 has no env of that base name.
    """
    match = _VERSION.match(name)
    if match is None:
        return None
    same_base = _installed(match.group("base"))
    if name in same_base:
        return name
    if len(same_base) != 1:
        return None
    installed = same_base[0]
    if not (is_simple_spread(name) and is_simple_spread(installed)):
        warnings.warn(
            f"The installed mpe2 has {installed!r}, not {name!r}: using {installed!r}. Its behaviour may differ "
            f"from {name!r}. Fix: ask for {installed!r}, or install the mpe2 release that has {name!r}.",
            stacklevel=3,
        )
    return installed


def mpe2_module(base: str) -> ModuleType:
    """The installed mpe2 module of an env by its unversioned name, e.g. ``mpe2_module("simple_spread")``.

    :param base: the env's name without ``_vN``.
    :return: the module (with ``env``, ``parallel_env``, ``raw_env``).
    :raises ValueError: when mpe2 has no such env.
    """
    names = _installed(base)
    if len(names) != 1:
        raise ValueError(f"The installed mpe2 has no single {base!r} env (found {names}). Known: {mpe2_names()}.")
    return importlib.import_module(f"mpe2.{names[0]}")
