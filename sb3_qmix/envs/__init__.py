"""Multi-agent env adapters: PettingZoo ``ParallelEnv`` -> gymnasium env -> SB3 VecEnv."""

from sb3_qmix.envs.adapter import ParallelEnvAdapter
from sb3_qmix.envs.entities import EntityLayout, register_entity_layout
from sb3_qmix.envs.make import has_vectorized_port, make_ma_vec_env, make_parallel_env
from sb3_qmix.envs.two_step import TwoStepGame
from sb3_qmix.envs.vec_lbf import VecLbf
from sb3_qmix.envs.vec_rware import VecRware
from sb3_qmix.envs.vec_simple_spread import VecSimpleSpread

__all__ = [
    "EntityLayout",
    "ParallelEnvAdapter",
    "TwoStepGame",
    "VecLbf",
    "VecRware",
    "VecSimpleSpread",
    "has_vectorized_port",
    "make_ma_vec_env",
    "make_parallel_env",
    "register_entity_layout",
]
