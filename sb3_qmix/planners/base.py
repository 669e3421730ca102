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
    """An expert that picks joint actions from the adapter's observation Dict, shaped like an SB3 policy.

    ``predict`` takes the observation Dict of :class:`sb3_qmix.envs.ParallelEnvAdapter` batched
    over envs (``obs`` (n_envs, n_agents, obs_dim), ``state`` (n_envs, state_dim),
    ``action_mask`` (n_envs, n_agents, n_actions)) or one env's Dict without the batch axis. The
    base class handles batching and the mask; subclasses implement :meth:`_plan` on the batched
    entry they read (:attr:`reads`: the agents' observations, or the global state for the grid
    planners, see :class:`~sb3_qmix.planners.grid.GridPlanner`). A planner that reads something
    else overrides :meth:`_batch` too (:class:`~sb3_qmix.planners.random.RandomPlanner`: the mask alone).

    :param task: the task adapter, its registered name, or an environment to look it up
        from (see :func:`sb3_qmix.planners.get_task`)
    :param task_class: the adapter class the planner needs (``None``: any that fits :attr:`reads`)
    """

    #: the entry of the observation Dict that :meth:`_plan` reads: ``"obs"`` or ``"state"`` (another
    #: entry needs its own :meth:`_batch`)
    reads: str = "obs"
    #: ``True``: an action the mask forbids is an error (these planners pick available actions by
    #: construction); ``False``: it is returned as planned, and
    #: :class:`~sb3_qmix.common.callbacks.ExpertExplorationCallback` counts it as a failure
    strict_mask: bool = True

    def __init__(self, task: TaskLike = "simple_spread", task_class: type[TaskAdapter] | None = None) -> None:
        self.task: TaskAdapter = get_task(task)
        if task_class is not None and not isinstance(self.task, task_class):
            raise TypeError(
                f"{type(self).__name__} needs a {task_class.__name__} task, got {type(self.task).__name__} "
                f"({self.task.name!r}). Fix: use the planner made for that env."
            )
        if self.reads == "obs" and not self.task.reads_observations:  # fail now, not at the first predict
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

        :param observation: Dict with ``"obs"`` (or ``"state"``, for a planner that reads the
            global state) and optionally ``"action_mask"`` (all actions available when missing);
            batched or a single env
        :param state: planner memory; returned unchanged (planners here are stateless)
        :param episode_start: unused, for SB3 compatibility
        :param deterministic: unused, planners are deterministic
        :return: actions (n_envs, n_agents) int64, or (n_agents,) for an unbatched input,
            and ``state``
        """
        data, mask, batched = self._batch(observation)
        actions = np.asarray(self._plan(data, mask)).astype(np.int64)
        if self.strict_mask:
            check_actions(actions, mask)
        return (actions if batched else actions[0]), state

    def _batch(self, observation: Mapping[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray, bool]:
        """:return: the batched entry :attr:`reads`, the batched mask (all ones when missing), whether it was batched."""
        key = self.reads
        if key not in observation:
            what = "the agents' observations 'obs'" if key == "obs" else "the global 'state'"
            raise ValueError(
                f"{type(self).__name__} reads {what} of the adapter's Dict observation (got keys "
                f"{sorted(observation)}). Fix: pass the whole observation of make_ma_vec_env's env."
            )
        data = np.asarray(observation[key], dtype=np.float32 if key == "state" else None)
        per_env = 2 if key == "obs" else 1  # dims of one env's entry
        if data.ndim not in (per_env, per_env + 1):
            shape = (
                "(n_envs, n_agents, obs_dim) or (n_agents, obs_dim)" if key == "obs" else "(n_envs, state_dim) or (state_dim,)"
            )
            raise ValueError(f"{key!r} must have shape {shape}, got {data.shape}.")
        batched = data.ndim == per_env + 1
        data = data if batched else data[None]
        n_actions = self.task.dynamics.n_actions
        mask = observation.get("action_mask")
        if mask is not None:
            mask = np.asarray(mask)
            mask = mask if batched else mask[None]
        elif key == "obs":
            mask = np.ones((*data.shape[:2], n_actions), dtype=np.int8)
        elif observation.get("obs") is not None:
            mask = np.ones((data.shape[0], np.asarray(observation["obs"]).shape[-2], n_actions), dtype=np.int8)
        else:
            raise ValueError("the observation needs 'action_mask' or 'obs' to tell the number of agents.")
        n_agents = data.shape[1] if key == "obs" else mask.shape[1]
        if mask.shape != (data.shape[0], n_agents, n_actions):
            raise ValueError(
                f"action_mask has shape {mask.shape}, expected {(data.shape[0], n_agents, n_actions)} "
                f"for {key} of shape {data.shape}."
            )
        return data, mask, batched

    @abstractmethod
    def _plan(self, obs: np.ndarray, action_mask: np.ndarray) -> np.ndarray:
        """Plan joint actions for a batch.

        :param obs: the batched entry :attr:`reads`: per-agent observations (n_envs, n_agents,
            obs_dim), or global states (n_envs, state_dim)
        :param action_mask: available actions, shape (n_envs, n_agents, n_actions)
        :return: actions, shape (n_envs, n_agents), int64 (available under the mask when
            :attr:`strict_mask`)
        """
