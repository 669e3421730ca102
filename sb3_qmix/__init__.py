"""sb3_qmix: QMIX for cooperative multi-agent PettingZoo envs, in Stable-Baselines3 conventions."""

from __future__ import annotations

import importlib
import os
from typing import TYPE_CHECKING, Any

with open(os.path.join(os.path.dirname(__file__), "version.txt")) as _file:
    __version__ = _file.read().strip()

# Imported on first use (PEP 562), so `sb3-qmix --help` and `import sb3_qmix` do not load torch.
_EXPORTS = {
    "QMIX": "sb3_qmix.qmix",
    "AttnPolicy": "sb3_qmix.qmix",
    "MlpPolicy": "sb3_qmix.qmix",
    "RnnPolicy": "sb3_qmix.qmix",
    "ExpertExplorationCallback": "sb3_qmix.expert",
    "ParallelEnvAdapter": "sb3_qmix.envs",
    "make_ma_vec_env": "sb3_qmix.envs",
}

if TYPE_CHECKING:
    from sb3_qmix.envs import ParallelEnvAdapter, make_ma_vec_env
    from sb3_qmix.expert import ExpertExplorationCallback
    from sb3_qmix.qmix import QMIX, AttnPolicy, MlpPolicy, RnnPolicy


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        value = getattr(importlib.import_module(_EXPORTS[name]), name)
        globals()[name] = value  # later lookups skip this function
        return value
    raise AttributeError(f"module 'sb3_qmix' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted([*globals(), *_EXPORTS])


__all__ = [
    "QMIX",
    "AttnPolicy",
    "ExpertExplorationCallback",
    "MlpPolicy",
    "ParallelEnvAdapter",
    "RnnPolicy",
    "__version__",
    "make_ma_vec_env",
]
