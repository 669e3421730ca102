"""sb3_qmix: QMIX for cooperative multi-agent PettingZoo envs, in Stable-Baselines3 conventions."""

import os

from sb3_qmix.common.callbacks import ExpertExplorationCallback
from sb3_qmix.envs import ParallelEnvAdapter, make_ma_vec_env
from sb3_qmix.qmix import QMIX, AttnPolicy, MlpPolicy, RnnPolicy

with open(os.path.join(os.path.dirname(__file__), "version.txt")) as _file:
    __version__ = _file.read().strip()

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
