"""Helpers shared by the benchmark scripts (run as ``python benchmarks/NAME.py``)."""

from __future__ import annotations

import ast
import time
from typing import Any

import numpy as np


def parse_overrides(items: list[str]) -> dict:
    """``["gamma=0.9", "policy=MlpPolicy"]`` -> ``{"gamma": 0.9, "policy": "MlpPolicy"}`` (literals where they parse).

    :param items: ``KEY=VALUE`` strings.
    :return: the keyword arguments.
    """
    out = {}
    for item in items:
        key, _, value = item.partition("=")
        try:
            out[key] = ast.literal_eval(value)
        except (ValueError, SyntaxError):
            out[key] = value
    return out


def team_returns(planner: Any, episodes: int, n_agents: int, seed: int, rng_seed: int = 0) -> dict[str, Any]:
    """Team return of ``planner`` (None: uniform random) driving ``episodes`` envs stepped together.

    Episode ``k`` is the mpe2 env reset with seed ``seed + k``; every policy plays the same episodes.
    """
    from sb3_qmix.envs.mpe2_versions import mpe2_module

    simple_spread = mpe2_module("simple_spread")

    envs = [simple_spread.parallel_env(N=n_agents, max_cycles=25, local_ratio=0.5) for _ in range(episodes)]
    obs = [env.reset(seed=seed + k)[0] for k, env in enumerate(envs)]
    agents = envs[0].possible_agents
    rng = np.random.default_rng(rng_seed)
    returns = np.zeros(episodes)
    start, steps = time.perf_counter(), 0
    while envs[0].agents:
        batch = np.stack([np.stack([o[a] for a in agents]) for o in obs])  # (episodes, N, obs_dim)
        actions = rng.integers(0, 5, batch.shape[:2]) if planner is None else planner.predict({"obs": batch})[0]
        for k, env in enumerate(envs):
            obs[k], rewards, _, _, _ = env.step({a: int(actions[k, i]) for i, a in enumerate(agents)})
            returns[k] += sum(rewards.values())
        steps += 1
    return {
        "mean": float(returns.mean()),
        "std": float(returns.std()),
        "episodes": episodes,
        "per_episode": returns.round(3).tolist(),
        "seconds_per_step": round((time.perf_counter() - start) / steps, 3),
    }
