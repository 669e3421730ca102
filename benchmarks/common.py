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


def expert_rollouts(
    env: Any, planner: Any, steps: int, explore: float = 0.0, seed: int = 0
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """``planner`` playing the vector ``env`` for ``steps`` env steps in all (split over its envs).

    :param env: a vector env of ``make_ma_vec_env`` (left open).
    :param planner: an expert with ``predict``; one with ``predict_with_ties`` also gives its ties.
    :param explore: each agent's played action is a uniformly random one with this probability,
        so states off the expert's path are in the data too (the labels stay the expert's).
    :return: observations ``(steps, n_agents, obs_dim)``, the expert's actions ``(steps, n_agents)``
        and its ties ``(steps, n_agents, n_actions)`` bool (``None`` for a planner without them).
    """
    rng = np.random.default_rng(seed)
    obs = env.reset()
    observations, actions, ties = [], [], []
    for _ in range(-(-steps // env.num_envs)):
        if hasattr(planner, "predict_with_ties"):
            act, tie = planner.predict_with_ties(obs)
            ties.append(tie)
        else:
            act, _ = planner.predict(obs)
        act = np.asarray(act, dtype=np.int64)
        observations.append(obs["obs"].copy())
        actions.append(act)
        n_actions = obs["action_mask"].shape[-1]
        played = np.where(rng.random(act.shape) < explore, rng.integers(0, n_actions, act.shape), act)
        obs, _, _, _ = env.step(played)
    return (
        np.concatenate(observations)[:steps],
        np.concatenate(actions)[:steps],
        np.concatenate(ties)[:steps] if ties else None,
    )
