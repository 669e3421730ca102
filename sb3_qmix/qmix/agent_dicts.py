"""QMIX's inputs from outside its VecEnv: checking a team's Dict observation, reading a PettingZoo ``{agent: obs}`` dict."""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces

from sb3_qmix.envs.adapter import NO_OP, unpack_agent_obs


def check_team_shape(observation: dict[str, Any], observation_space: spaces.Dict) -> None:
    """Raise a clear error when ``observation`` is not the team the model was trained on.

    :param observation: the adapter's Dict observation, for one env or batched.
    :param observation_space: the model's observation space.
    :raises ValueError: naming the shapes expected and given.
    """
    for key in ("obs", "action_mask"):
        if key not in observation:
            raise ValueError(f"The observation has no {key!r} entry. Fix: pass the adapter's Dict observation.")
        expected = tuple(observation_space[key].shape)  # type: ignore[arg-type]
        got = tuple(np.shape(observation[key]))
        if got[-len(expected) :] != expected or len(got) not in (len(expected), len(expected) + 1):
            raise ValueError(
                f"observation[{key!r}] has shape {got}; this model expects {expected} for one env or "
                f"(n_envs, {', '.join(map(str, expected))}) for a batch ({expected[0]} agents). Fix: pass "
                "observations of the env the model was trained on (the same number of agents)."
            )


def from_agent_dict(
    agent_obs: dict[str, Any],
    agent_names: list[str] | None,
    observation_space: spaces.Dict,
    action_space: spaces.MultiDiscrete,
    agent_obs_dims: list[int] | None = None,
) -> dict[str, Any]:
    """One env's PettingZoo ``{agent: obs}`` dict as the adapter's Dict observation.

    Agents missing from the dict have left: they get only the no-op, as the adapter does.

    :param agent_obs: ``{agent: observation}`` (or ``{"observation", "action_mask"}`` dicts).
    :param agent_names: the model's agents, in order.
    :param observation_space: the model's observation space.
    :param action_space: the model's action space.
    :param agent_obs_dims: each agent's flat observation length in training (``None``: not known, not checked).
    :return: ``obs``, ``action_mask`` and ``present`` (the agents given).
    :raises ValueError: for unknown agents, or an observation of another size than in training.
    """
    if agent_names is None:
        raise ValueError("This model does not know its agents' names. Fix: pass the adapter's Dict observation.")
    unknown = set(agent_obs) - set(agent_names)
    if unknown:
        raise ValueError(f"Unknown agents {sorted(unknown)}; this model was trained with {agent_names}.")
    n_agents, obs_dim = observation_space["obs"].shape  # type: ignore[misc]
    n_actions = int(action_space.nvec[0])
    obs = np.zeros((n_agents, obs_dim), dtype=np.float32)
    mask = np.zeros((n_agents, n_actions), dtype=np.int8)
    every_action = np.ones(n_actions, dtype=np.int8)  # the model does not know each agent's own count
    for i, agent in enumerate(agent_names):
        if agent not in agent_obs:
            mask[i, NO_OP] = 1
            continue
        raw = agent_obs[agent]
        size = int(np.size(raw["observation"] if isinstance(raw, dict) and "observation" in raw else raw))
        if agent_obs_dims is not None and size != agent_obs_dims[i]:
            raise ValueError(
                f"{agent}'s observation has {size} entries; this model was trained on {agent_obs_dims[i]} "
                f"({n_agents} agents {agent_names}). Fix: pass observations of the env the model was "
                "trained on (the same number of agents, e.g. simple_spread's N)."
            )
        obs[i], mask[i] = unpack_agent_obs(raw, obs_dim, every_action)
    return {"obs": obs, "action_mask": mask, "present": set(agent_obs)}
