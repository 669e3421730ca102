"""Small PettingZoo ParallelEnvs used by the tests."""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo.utils.env import ParallelEnv


class HeteroEnv(ParallelEnv):
    """Two unlike agents: ``a`` (obs 3, 2 actions) and ``b`` (obs 5, 4 actions).

    ``a`` terminates after ``a_steps`` steps; ``b`` is truncated at ``limit``. Each live agent
    gets reward 1 per step (``b`` gets 10), so the team reward tells who was counted.
    """

    metadata = {"name": "hetero_v0"}

    def __init__(self, a_steps: int = 2, limit: int = 4, changing_agents: bool = False) -> None:
        self.possible_agents = ["a", "b"]
        self.agents: list[str] = []
        self.a_steps, self.limit, self.changing_agents = a_steps, limit, changing_agents
        self._spaces = {"a": spaces.Box(-1, 1, (3,), np.float32), "b": spaces.Box(-1, 1, (5,), np.float32)}
        self._actions = {"a": spaces.Discrete(2), "b": spaces.Discrete(4)}
        self.t = 0
        self.n_resets = 0
        self.last_actions: dict[str, int] = {}

    def observation_space(self, agent: str) -> spaces.Space:
        return self._spaces[agent]

    def action_space(self, agent: str) -> spaces.Space:
        return self._actions[agent]

    def _obs(self) -> dict[str, np.ndarray]:
        value = 0.1 * (self.t + 1)
        return {agent: np.full(self._spaces[agent].shape, value, np.float32) for agent in self.agents}

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[dict, dict]:
        self.n_resets += 1
        self.agents = ["a"] if self.changing_agents and self.n_resets > 1 else list(self.possible_agents)
        self.t = 0
        return self._obs(), {agent: {} for agent in self.agents}

    def step(self, actions: dict[str, int]) -> tuple[dict, dict, dict, dict, dict]:
        self.last_actions = dict(actions)
        self.t += 1
        agents = list(self.agents)
        rewards = {agent: (1.0 if agent == "a" else 10.0) for agent in agents}
        terminations = {agent: agent == "a" and self.t >= self.a_steps for agent in agents}
        truncations = {agent: agent == "b" and self.t >= self.limit for agent in agents}
        observations = self._obs()
        self.agents = [agent for agent in agents if not (terminations[agent] or truncations[agent])]
        return observations, rewards, terminations, truncations, {agent: {} for agent in agents}


class ContinuousEnv(HeteroEnv):
    """Like :class:`HeteroEnv` but agent ``b`` has a continuous action space."""

    def __init__(self) -> None:
        super().__init__()
        self._actions = {"a": spaces.Discrete(2), "b": spaces.Box(-1, 1, (2,), np.float32)}


def hetero_env() -> HeteroEnv:
    """Factory addressed as ``tests.toy_envs:hetero_env`` / ``toy_envs:hetero_env``."""
    return HeteroEnv()


class EarlyEndEnv(HeteroEnv):
    """Like :class:`HeteroEnv` (same agents and spaces) but both agents terminate together, early.

    Episode ``k`` lasts ``lengths[k % len(lengths)]`` steps, all below ``max_cycles`` (the episode
    limit QMIX reads), as LBF's episodes end once the food is eaten.
    """

    def __init__(self, lengths: tuple[int, ...] = (3, 5, 10), max_cycles: int = 12) -> None:
        super().__init__()
        self.lengths, self.max_cycles = lengths, max_cycles

    def step(self, actions: dict[str, int]) -> tuple[dict, dict, dict, dict, dict]:
        self.t += 1
        agents = list(self.agents)
        end = self.t >= self.lengths[(self.n_resets - 1) % len(self.lengths)]
        self.agents = [] if end else agents
        return (self._obs(), {agent: 1.0 for agent in agents}, {agent: end for agent in agents},
                {agent: False for agent in agents}, {agent: {} for agent in agents})  # fmt: skip
