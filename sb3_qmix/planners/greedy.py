"""Scripted baseline: Hungarian assignment of agents to landmarks, then head straight there."""

from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment

from sb3_qmix.planners.base import BasePlanner, masked_argmin
from sb3_qmix.planners.tasks import TaskLike, WorldView


def hungarian_assignment(agent_pos: np.ndarray, landmark_pos: np.ndarray) -> np.ndarray:
    """Assign each agent one landmark so that the summed distance is smallest.

    :param agent_pos: agent positions, shape (n_envs, n_agents, 2)
    :param landmark_pos: landmark positions, shape (n_envs, n_landmarks, 2)
    :return: landmark index of each agent, shape (n_envs, n_agents), int64; -1 for agents
        left without one when there are fewer landmarks than agents
    """
    n_envs, n_agents, _ = agent_pos.shape
    cost = np.linalg.norm(agent_pos[:, :, None, :] - landmark_pos[:, None, :, :], axis=-1)  # (E, N, L)
    assignment = np.full((n_envs, n_agents), -1, dtype=np.int64)
    for env in range(n_envs):  # scipy solves one matrix at a time; ~10 us each
        rows, cols = linear_sum_assignment(cost[env])
        assignment[env, rows] = cols
    return assignment


def assigned_goals(view: WorldView) -> np.ndarray:
    """Goal position of every agent under the Hungarian assignment.

    :param view: the world view
    :return: goal positions, shape (n_envs, n_agents, 2); an agent without a landmark keeps
        its own position as goal
    """
    assignment = hungarian_assignment(view.agent_pos, view.landmark_pos)
    goals = np.take_along_axis(view.landmark_pos, np.maximum(assignment, 0)[..., None], axis=1)
    return np.where(assignment[..., None] >= 0, goals, view.agent_pos)


class HungarianPlanner(BasePlanner):
    """Assign agents to landmarks (Hungarian method on distances) and move towards them.

    Ignores other agents, so it collides where paths cross or landmarks are close.

    :param task: task adapter, its name, or an env to look it up from
    :param velocity_lead: True: account for momentum, picking the action whose predicted
        position (two env steps ahead, the first position an action can change) is closest
        to the goal. False: thrust along the larger displacement component, no-op within
        ``stop_radius``; this overshoots because the agent keeps its velocity
    :param stop_radius: distance to the goal under which the naive policy does nothing
    """

    def __init__(self, task: TaskLike = "simple_spread", velocity_lead: bool = True, stop_radius: float = 0.05) -> None:
        super().__init__(task)
        self.velocity_lead = velocity_lead
        self.stop_radius = stop_radius

    def _plan(self, obs: np.ndarray, action_mask: np.ndarray) -> np.ndarray:
        view = self.task.parse(obs)
        goals = assigned_goals(view)  # (E, N, 2)
        dirs = self.task.dynamics.action_dirs  # (A, 2)
        if self.velocity_lead:
            # position two steps on for each action: (E, N, A, 2)
            lead = self.task.dynamics.rollout(view.agent_pos[:, :, None], view.agent_vel[:, :, None], dirs, 2)[-1]
            costs = np.linalg.norm(lead - goals[:, :, None], axis=-1)
        else:
            delta = goals - view.agent_pos  # (E, N, 2)
            # cost = -progress along the action direction, larger axis only; no-op within the radius
            axis_mask = np.abs(delta) >= np.abs(delta).max(axis=-1, keepdims=True)  # (E, N, 2)
            progress = np.einsum("enk,ak->ena", delta * axis_mask, dirs)  # (E, N, A)
            close = np.linalg.norm(delta, axis=-1) < self.stop_radius  # (E, N)
            costs = np.where(close[..., None], np.abs(dirs).sum(-1), -progress)
        return masked_argmin(costs, action_mask)
