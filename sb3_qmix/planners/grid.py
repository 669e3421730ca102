"""Shared parts of the grid-world experts (RWARE, LBF): the ``predict`` wrapper and space-time A*.

Grid experts read the adapter's global ``state`` (see :mod:`sb3_qmix.envs.grid_states`): in
RWARE an agent observes only the 3x3 cells around it, which does not say where the requested
shelves are, so no competent expert can work from the observations alone.
"""

from __future__ import annotations

import heapq
from abc import abstractmethod
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from sb3_qmix.planners.base import BasePlanner
from sb3_qmix.planners.tasks import TaskAdapter, TaskLike


@dataclass(frozen=True)
class GridActions:
    """The discrete actions of a grid world (what ``predict`` checks masks against).

    :param names: action names in index order
    """

    names: tuple[str, ...]

    @property
    def n_actions(self) -> int:
        """:return: number of discrete actions"""
        return len(self.names)


class GridTask(TaskAdapter):
    """A task adapter that reads one env's global state vector instead of the observations.

    :param actions: the env's actions
    """

    reads_observations = False

    def __init__(self, actions: GridActions) -> None:
        super().__init__()
        self.dynamics = actions  # type: ignore[assignment]  # BasePlanner-style code reads dynamics.n_actions

    def parse(self, obs: np.ndarray) -> Any:
        """Grid tasks need the global state; see :meth:`parse_state`.

        :raises TypeError: always
        """
        raise TypeError(
            f"the {self.name} task reads the adapter's global state, not the observations: call "
            "parse_state(state, n_agents), or pass the whole Dict observation to a grid planner's predict."
        )

    @abstractmethod
    def parse_state(self, state: np.ndarray, n_agents: int) -> Any:
        """Read one env's world from its global state vector.

        :param state: the adapter's ``state`` of one env, shape ``(state_dim,)``
        :param n_agents: number of agents
        :return: the task's world view
        """


class GridPlanner(BasePlanner):
    """Base of the grid experts: SB3-style ``predict`` over the adapter's Dict observation.

    Subclasses implement :meth:`plan_env` for one env's global state; ``predict``
    (:meth:`BasePlanner.predict <sb3_qmix.planners.base.BasePlanner.predict>`, reading ``state``)
    loops over the batch. An action the env's action mask forbids is returned as planned (not
    replaced by an available one): :class:`~sb3_qmix.common.callbacks.ExpertExplorationCallback`
    counts such an env as a failure and uses the agents' own actions there, so the action is never
    taught. Planners keep no memory between calls (each call replans from the state), so any
    subset of envs can be handed over at any step.

    :param task: the task adapter, its registered name, or an env to look it up from
    :param task_class: the adapter class this planner needs
    """

    reads = "state"
    strict_mask = False

    task: GridTask  # (the base's TaskAdapter, narrowed: grid planners parse the global state)

    def __init__(self, task: TaskLike, task_class: type[GridTask]) -> None:
        super().__init__(task, task_class)

    def _plan(self, obs: np.ndarray, action_mask: np.ndarray) -> np.ndarray:
        """Plan each env from its global state (``obs`` holds the states, ``(n_envs, state_dim)``)."""
        return np.stack([self.plan_env(obs[e], action_mask[e])[0] for e in range(obs.shape[0])])

    def predict_with_ties(self, observation: Mapping[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """Joint actions and, per agent, the actions as good as the planned one (its tie-break's other choices).

        A planner that knows its ties returns them as ``"ties"`` in :meth:`plan_env`'s dict; the
        others tie nothing (the planned action alone).

        :param observation: the adapter's Dict observation, batched over envs
        :return: actions ``(n_envs, n_agents)`` int64 and ties ``(n_envs, n_agents, n_actions)``
            bool, the planned action included
        """
        data, mask, batched = self._batch(observation)
        if not batched:
            raise ValueError("predict_with_ties takes a batched observation (a leading n_envs axis).")
        plans = [self.plan_env(data[e], mask[e]) for e in range(data.shape[0])]
        actions = np.stack([a for a, _ in plans]).astype(np.int64)
        ties = np.zeros(mask.shape, dtype=bool)
        for e, (planned, info) in enumerate(plans):
            ties[e] = info["ties"] if "ties" in info else np.eye(mask.shape[-1], dtype=bool)[planned]
        return actions, ties

    @abstractmethod
    def plan_env(self, state: np.ndarray, action_mask: np.ndarray) -> tuple[np.ndarray, dict[str, Any]]:
        """Plan one env.

        :param state: its global state, shape ``(state_dim,)``
        :param action_mask: its action mask, shape ``(n_agents, n_actions)``
        :return: actions ``(n_agents,)`` and a dict describing the plan (targets, roles, paths)
        """


def spacetime_astar(
    start: int,
    successors: Callable[[int, int], Iterable[int]],
    heuristic: Callable[[int], float],
    is_goal: Callable[[int, int], bool],
    horizon: int,
    max_expansions: int,
) -> tuple[list[int], bool]:
    """A* over (node, time) with unit step costs; waiting is whatever ``successors`` allows.

    Written here rather than taken from a library: grid A* libraries have no time axis for the
    reservations of agents planned earlier. Time stops advancing at ``horizon`` (later ticks look
    like the last one), which bounds the search.

    :param start: start node at tick 0
    :param successors: ``successors(node, t)`` -> nodes reachable at tick ``t + 1`` (reservations applied)
    :param heuristic: admissible steps-to-goal estimate; ``inf`` prunes a node
    :param is_goal: ``is_goal(node, t)``: the search may stop there
    :param horizon: last tick with its own reservations
    :param max_expansions: node budget; when spent, the path to the expanded node closest to the goal
    :return: the nodes at ticks 0, 1, ..., and whether it reached a goal
    """
    h0 = heuristic(start)
    heap: list[tuple[float, float, int, int]] = [(h0, h0, 0, start)]
    parent: dict[tuple[int, int], tuple[int, int] | None] = {(0, start): None}
    closed: set[tuple[int, int]] = set()
    best, best_rank = (0, start), (h0, 0)
    found = False
    expansions = 0
    while heap and expansions < max_expansions:
        _, h, t, node = heapq.heappop(heap)
        key = (t, node)
        if key in closed:
            continue
        closed.add(key)
        if is_goal(node, t):
            best, found = key, True
            break
        if (h, t) < best_rank:
            best, best_rank = key, (h, t)
        expansions += 1
        nt = t + 1 if t < horizon else horizon
        for nxt in successors(node, t):
            nk = (nt, nxt)
            if nk in parent:
                continue
            hn = heuristic(nxt)
            if hn == float("inf"):
                continue
            parent[nk] = key
            heapq.heappush(heap, (nt + hn, hn, nt, nxt))
    path = []
    cursor: tuple[int, int] | None = best
    while cursor is not None:
        path.append(cursor[1])
        cursor = parent[cursor]
    return path[::-1], found


class Reservations:
    """Cells taken per tick by agents planned earlier (vertex and swap reservations).

    :param n_cells: number of grid cells
    :param horizon: ticks past this one count as this one
    """

    def __init__(self, n_cells: int, horizon: int) -> None:
        self.n_cells, self.horizon = n_cells, horizon
        self.vertex: set[int] = set()
        self.edge: set[int] = set()
        self.last: dict[int, int] = {}  # cell -> last tick it is reserved

    def _t(self, t: int) -> int:
        return t if t < self.horizon else self.horizon

    def take(self, cell: int, t: int) -> None:
        """Reserve ``cell`` at tick ``t``."""
        t = self._t(t)
        self.vertex.add(t * self.n_cells + cell)
        self.last[cell] = max(self.last.get(cell, -1), t)

    def take_path(self, cells: list[int], hold: int) -> None:
        """Reserve a path (cells at ticks 0, 1, ...) and its end for ``hold`` more ticks."""
        for t, cell in enumerate(cells):
            self.take(cell, t)
            if t and cells[t - 1] != cell:
                self.edge.add((self._t(t - 1) * self.n_cells + cells[t - 1]) * self.n_cells + cell)
        for k in range(1, hold + 1):
            self.take(cells[-1], len(cells) - 1 + k)

    def free(self, cell: int, t: int) -> bool:
        """:return: whether ``cell`` is free at tick ``t``."""
        return self._t(t) * self.n_cells + cell not in self.vertex

    def swap(self, src: int, dst: int, t: int) -> bool:
        """:return: whether someone moves ``dst -> src`` between ticks ``t`` and ``t + 1``."""
        return (self._t(t) * self.n_cells + dst) * self.n_cells + src in self.edge

    def settled(self, cell: int, t: int) -> bool:
        """:return: whether nobody needs ``cell`` from tick ``t`` on (an agent may stay there)."""
        return self.last.get(cell, -1) < self._t(t)
