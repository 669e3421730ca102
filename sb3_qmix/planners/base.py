"""The planner interface: an SB3-style ``predict`` over the adapter's observation Dict."""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping
from typing import Any

import numpy as np

from sb3_qmix.planners.tasks import TaskAdapter, TaskLike, get_task


def check_actions(actions: np.ndarray, action_mask: np.ndarray) -> None:
    """Raise unless every action is in range and available.

    :param actions: joint actions, shape (n_envs, n_agents)
    :param action_mask: 1 where an action is available, shape (n_envs, n_agents, n_actions)
    :raises ValueError: naming the first offending environment and agent
    """
    actions = np.asarray(actions)
    action_mask = np.asarray(action_mask)
    if actions.shape != action_mask.shape[:-1]:
        raise ValueError(
            f"actions of shape {actions.shape} do not match action_mask of shape {action_mask.shape} "
            "(expected (n_envs, n_agents) and (n_envs, n_agents, n_actions))."
        )
    n_actions = action_mask.shape[-1]
    in_range = (actions >= 0) & (actions < n_actions)
    picked = np.take_along_axis(action_mask, np.clip(actions, 0, n_actions - 1)[..., None], axis=-1)[..., 0]
    available = in_range & picked.astype(bool)
    if not available.all():
        env, agent = np.argwhere(~available)[0]
        raise ValueError(
            f"action {actions[env, agent]} of agent {agent} in env {env} is not available "
            f"(action_mask {action_mask[env, agent].tolist()})."
        )


def masked_argmin(costs: np.ndarray, action_mask: np.ndarray) -> np.ndarray:
    """Cheapest available action per agent, so planners respect the mask by construction.

    :param costs: cost of each action, shape (n_envs, n_agents, n_actions); ties go to the
        lowest action index (no-op first)
    :param action_mask: 1 where an action is available, shape (n_envs, n_agents, n_actions)
    :return: actions, shape (n_envs, n_agents), int64
    :raises ValueError: if some agent has no available action
    """
    mask = np.asarray(action_mask).astype(bool)
    if not mask.any(axis=-1).all():
        env, agent = np.argwhere(~mask.any(axis=-1))[0]
        raise ValueError(f"agent {agent} in env {env} has no available action (all-zero action_mask).")
    return np.where(mask, costs, np.inf).argmin(axis=-1).astype(np.int64)


class BasePlanner(ABC):
    """An expert that picks joint actions from observations, shaped like an SB3 policy.

    ``predict`` takes the observation Dict of :class:`sb3_qmix.envs.ParallelEnvAdapter`
    batched over envs (``obs`` (n_envs, n_agents, obs_dim), ``action_mask``
    (n_envs, n_agents, n_actions)) or one env's Dict without the batch axis. Subclasses
    implement :meth:`_plan` on the batched arrays; the base class handles batching and
    checks that every action is available.

    :param task: the task adapter, its registered name, or an environment to look it up
        from (see :func:`sb3_qmix.planners.get_task`)
    """

    def __init__(self, task: TaskLike = "simple_spread") -> None:
        self.task: TaskAdapter = get_task(task)
        if not self.task.reads_observations:  # it cannot parse observations: fail now, not at the first predict
            raise TypeError(
                f"{type(self).__name__} plans from the agents' observations, which the {self.task.name!r} grid task "
                "does not read. Fix: use that env's grid planner (RwarePlanner, LbfPlanner; expert 'rware' / 'lbf')."
            )

    def predict(
        self,
        observation: Mapping[str, np.ndarray],
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, Any]:
        """Choose joint actions.

        :param observation: Dict with ``"obs"`` and optionally ``"action_mask"`` (all actions
            available when missing) and ``"state"``; batched or a single env
        :param state: planner memory; returned unchanged (planners here are stateless)
        :param episode_start: unused, for SB3 compatibility
        :param deterministic: unused, planners are deterministic
        :return: actions (n_envs, n_agents) int64, or (n_agents,) for an unbatched input,
            and ``state``
        """
        if "obs" not in observation:
            raise ValueError(
                f"planner observation needs an 'obs' entry (got keys {sorted(observation)}); "
                "pass the Dict observation of ParallelEnvAdapter."
            )
        obs = np.asarray(observation["obs"])
        batched = obs.ndim == 3
        if obs.ndim == 2:
            obs = obs[None]
        elif obs.ndim != 3:
            raise ValueError(f"'obs' must have shape (n_envs, n_agents, obs_dim) or (n_agents, obs_dim), got {obs.shape}.")
        n_envs, n_agents, _ = obs.shape
        n_actions = self.task.dynamics.n_actions
        mask = observation.get("action_mask")
        if mask is None:
            mask = np.ones((n_envs, n_agents, n_actions), dtype=np.int8)
        else:
            mask = np.asarray(mask)
            if not batched:
                mask = mask[None]
            if mask.shape != (n_envs, n_agents, n_actions):
                raise ValueError(
                    f"action_mask has shape {mask.shape}, expected {(n_envs, n_agents, n_actions)} "
                    f"for obs of shape {obs.shape}."
                )
        actions = self._plan(obs, mask)
        check_actions(actions, mask)
        return (actions if batched else actions[0]), state

    @abstractmethod
    def _plan(self, obs: np.ndarray, action_mask: np.ndarray) -> np.ndarray:
        """Plan joint actions for a batch.

        :param obs: per-agent observations, shape (n_envs, n_agents, obs_dim)
        :param action_mask: available actions, shape (n_envs, n_agents, n_actions)
        :return: actions, shape (n_envs, n_agents), int64, available under the mask
        """
