"""The two-step cooperative matrix game of the QMIX paper (Rashid et al., 2018, Fig. 3)."""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo.utils.env import ParallelEnv

# Step 1: agent_0's action picks the second-step state (0 -> 2A, 1 -> 2B); no reward.
# Step 2: state 2A pays 7 whatever the actions; state 2B pays the matrix below.
PAYOFF_2A = np.full((2, 2), 7.0, dtype=np.float32)
PAYOFF_2B = np.array([[0.0, 1.0], [1.0, 8.0]], dtype=np.float32)
OPTIMAL_RETURN = 8.0  # agent_0 picks B (1) in step 1, then both pick B (1)
VDN_RETURN = 7.0  # what an additive decomposition settles on (QMIX paper, Table 1)


class TwoStepGame(ParallelEnv):
    """Two agents, two actions, two steps; agents observe the one-hot state ``[1, 2A, 2B]``.

    The optimal joint policy returns 8, but reaching it needs the non-additive payoff of
    state 2B, which QMIX's monotonic mixer can represent and VDN's sum cannot.
    """

    metadata = {"name": "two_step_v0", "render_modes": []}

    def __init__(self) -> None:
        self.possible_agents = ["agent_0", "agent_1"]
        self.agents: list[str] = []
        self._obs_space = spaces.Box(0.0, 1.0, (3,), np.float32)
        self._act_space = spaces.Discrete(2)
        self.state_space = spaces.Box(0.0, 1.0, (3,), np.float32)
        self._state = 0
        self.render_mode = None
        self.max_cycles = 2

    def observation_space(self, agent: str) -> spaces.Space:
        return self._obs_space

    def action_space(self, agent: str) -> spaces.Space:
        return self._act_space

    def state(self) -> np.ndarray:
        one_hot = np.zeros(3, dtype=np.float32)
        one_hot[self._state] = 1.0
        return one_hot

    def _observations(self) -> dict[str, np.ndarray]:
        return {agent: self.state() for agent in self.agents}

    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, dict]]:
        self.agents = list(self.possible_agents)
        self._state = 0
        return self._observations(), {agent: {} for agent in self.agents}

    def step(self, actions: dict[str, int]) -> tuple[dict, dict, dict, dict, dict]:
        a0, a1 = int(actions["agent_0"]), int(actions["agent_1"])
        if self._state == 0:
            self._state = 1 + a0
            reward, done = 0.0, False
        else:
            payoff = PAYOFF_2A if self._state == 1 else PAYOFF_2B
            reward, done = float(payoff[a0, a1]), True
        agents = list(self.agents)
        observations = self._observations()
        rewards = {agent: reward / len(agents) for agent in agents}  # team reward splits evenly
        terminations = {agent: done for agent in agents}
        truncations = {agent: False for agent in agents}
        infos: dict[str, dict] = {agent: {} for agent in agents}
        if done:
            self.agents = []
        return observations, rewards, terminations, truncations, infos

    def render(self) -> None:
        return None

    def close(self) -> None:
        return None


def parallel_env() -> TwoStepGame:
    """Factory in the PettingZoo style.

    :return: a new :class:`TwoStepGame`.
    """
    return TwoStepGame()
