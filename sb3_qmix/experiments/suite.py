"""Suites: the experiments and seeds of ``sb3-qmix benchmark``, each experiment's config validated on load.

.. code-block:: yaml

    seeds: 5                       # a count (seeds 0..4) or a list
    overrides: {}                  # merged into every experiment's config
    experiments:
      - config: exp2_qmix_attn.yaml            # relative to the suite file
      - name: qmix_attn_n5
        config: exp2_qmix_attn.yaml
        overrides: {env_kwargs: {N: 5}}        # merged into the config (dicts key by key)
"""

from __future__ import annotations

import os
import re
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sb3_qmix.experiments.config import load_config, merge
from sb3_qmix.experiments.settings import ExperimentConfig
from sb3_qmix.experiments.validation import ConfigError, check_keys, is_int, mapping
from sb3_qmix.experiments.yaml_io import read_yaml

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
    if is_int(value):
        if value < 1:
            raise ConfigError(f"{file}: 'seeds' must be >= 1, got {value}.")
        return list(range(value))
    if isinstance(value, list) and value and all(is_int(s) and s >= 0 for s in value):
        if len(set(value)) != len(value):
            raise ConfigError(f"{file}: 'seeds' lists a seed twice: {value}.")
        return list(value)
    raise ConfigError(f"{file}: 'seeds' must be a count (e.g. 5) or a list of seeds >= 0 (e.g. [0, 1, 2]), got {value!r}.")


def load_suite(path: str | os.PathLike[str], seeds: int | list[int] | None = None) -> Suite:
    """Load a suite file and validate every experiment config it lists.

    :param path: the suite YAML.
    :param seeds: replaces the suite's ``seeds``: a count (seeds ``0..seeds-1``) or a list of seeds.
    :return: the suite.
    :raises ConfigError: naming the file and the bad key (a config's own errors name that config).
    """
    path = Path(path)
    file = str(path)
    data = read_yaml(path)
    if not isinstance(data, Mapping):
        raise ConfigError(f"{file}: a suite must be a mapping with an 'experiments' list, got {type(data).__name__}.")
    check_keys(data, list(SUITE_KEYS), file, "")
    entries = data.get("experiments")
    if not isinstance(entries, list) or not entries:
        raise ConfigError(f"{file}: 'experiments' must be a non-empty list of {{config: FILE}} entries.")
    seed_list = _seeds(seeds if seeds is not None else data.get("seeds", 1), file)
    common = mapping(data.get("overrides"), file, "overrides")
    experiments: dict[str, ExperimentConfig] = {}
    for i, entry in enumerate(entries):
        where = f"experiments[{i}]"
        if isinstance(entry, str):
            entry = {"config": entry}
        entry = mapping(entry, file, where)
        check_keys(entry, list(EXPERIMENT_KEYS), file, where)
        if not isinstance(entry.get("config"), str):
            raise ConfigError(f"{file}: '{where}.config' must name a config file (relative to the suite file).")
        config_path = path.parent / entry["config"]
        if not config_path.is_file():
            raise ConfigError(f"{file}: '{where}.config': {config_path} does not exist.")
        overrides = merge(common, mapping(entry.get("overrides"), file, f"{where}.overrides"))
        name = entry.get("name")
        if name is not None and (not isinstance(name, str) or not re.fullmatch(r"[\w.\-]+", name)):
            raise ConfigError(f"{file}: '{where}.name' must be letters, digits, '_', '-', '.', got {name!r}.")
        config = load_config(config_path, overrides or None, name=name, overrides_source=f"{file} ({where}.overrides)")
        if config.name in experiments:
            raise ConfigError(f"{file}: two experiments are named {config.name!r}. Fix: give one a 'name:'.")
        experiments[config.name] = config
    return Suite(experiments=experiments, seeds=seed_list, source=file, description=str(data.get("description") or ""))
