"""Reading and writing the YAML of configs and suites (PyYAML's safe loader, with ``1e-3`` read as a float)."""

from __future__ import annotations

import os
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from sb3_qmix.experiments.validation import ConfigError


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


def plain(value: Any) -> Any:
    """Tuples to lists, recursively (PyYAML's safe_dump writes no tuples).

    :param value: data.
    :return: the same data with lists for tuples and string keys.
    """
    if isinstance(value, Mapping):
        return {str(k): plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    return value


def write_yaml(data: Any, path: str | os.PathLike[str]) -> None:
    """Write data as YAML (key order kept).

    :param data: plain data (dicts, lists, scalars).
    :param path: the file.
    """
    with open(path, "w", encoding="utf-8") as f:
        _yaml().safe_dump(plain(data), f, sort_keys=False)
