"""An LBF expert: food allocated to groups whose levels add up, space-time A* to adjacent cells, loading together.

Level-based foraging (``lbforaging``, e.g. ``"lbforaging:Foraging-8x8-2p-2f-coop-v3"``): agents
with levels move on a grid (``NONE``, ``NORTH``, ``SOUTH``, ``WEST``, ``EAST``, ``LOAD``); a food
item is collected when the agents next to it that ``LOAD`` in the same step have levels adding
up to at least its level. Food cells cannot be entered; two agents moving into one cell (or one
into a cell another stays in) all stay where they are; swapping cells is allowed.

The planner reads the adapter's global state (:func:`sb3_qmix.envs.grid_states.lbf_state`), which
with the default full sight is what each agent observes.
"""

from __future__ import annotations

import itertools
from collections import OrderedDict, deque
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.optimize import linear_sum_assignment

from sb3_qmix.envs.grid_states import lbf_layout
from sb3_qmix.planners.grid import GridActions, GridPlanner, GridTask, Reservations, spacetime_astar
from sb3_qmix.planners.tasks import TaskLike, register_task

NONE, NORTH, SOUTH, WEST, EAST, LOAD = range(6)
LBF_ACTIONS = GridActions(("none", "north", "south", "west", "east", "load"))
MOVES = {NORTH: (-1, 0), SOUTH: (1, 0), WEST: (0, -1), EAST: (0, 1)}  # (d_row, d_col)
INF = float("inf")


@dataclass(frozen=True)
class LbfWorld:
    """One foraging field as the planner sees it.

    :param n_rows: field rows
    :param n_cols: field columns
    :param food: remaining food ``(n_food, 3)`` as ``(row, col, level)``
    :param pos: agent cells ``(n_agents, 2)`` as ``(row, col)``
    :param level: agent levels ``(n_agents,)``
    """

    n_rows: int
    n_cols: int
    food: np.ndarray
    pos: np.ndarray
    level: np.ndarray

    def cell(self, row: int, col: int) -> int:
        """:return: flat cell ``row * n_cols + col``"""
        return row * self.n_cols + col


class LbfTask(GridTask):
    """LBF's global state (see :func:`sb3_qmix.envs.grid_states.lbf_state`) as an :class:`LbfWorld`."""

    name = "lbforaging"

    def __init__(self) -> None:
        super().__init__(LBF_ACTIONS)

    def parse_state(self, state: np.ndarray, n_agents: int) -> LbfWorld:
        """:return: the world of one env's state vector (raises ``ValueError`` for another layout)"""
        n_rows, n_cols, foods, players = lbf_layout(state, n_agents)
        foods = foods[foods[:, 2] > 0].round().astype(np.int64)
        players = players.round().astype(np.int64)
        return LbfWorld(n_rows, n_cols, foods, players[:, :2], players[:, 2])


register_task("lbforaging", LbfTask)
register_task("lbf", LbfTask)


class LbfPlanner(GridPlanner):
    """Collect every food item with groups of agents whose levels add up.

    Every call:

    1. Allocation: each agent is given one remaining food item; among all such maps (or a
       greedy one when there are more than ``max_allocations``) the planner keeps the one that
       serves the most items (a group's levels reach the item's level), then the one whose groups
       are together soonest (sum over items of the group's last arrival), on exact grid distances.
       Group members get distinct cells next to their item (Hungarian method).
    2. Paths: prioritised space-time A* to those cells, food cells blocked, no two agents in one
       cell at one tick; a plan without a path is tried again with that agent first.
    3. Agents next to their item wait until the whole group is there, then all ``LOAD`` together.

    :param task: the task adapter or its name
    :param horizon: ticks with their own reservations (``None``: ``2 * (rows + cols)``)
    :param max_expansions: node budget of one agent's search
    :param max_allocations: largest number of agent -> food maps scored exhaustively
    :param restarts: plans tried again with an agent that found no path moved first
    """

    def __init__(
        self,
        task: TaskLike = "lbforaging",
        horizon: int | None = None,
        max_expansions: int = 3000,
        max_allocations: int = 4096,
        restarts: int = 2,
    ) -> None:
        super().__init__(task, LbfTask)
        self.horizon = horizon
        self.max_expansions = int(max_expansions)
        self.max_allocations = int(max_allocations)
        self.restarts = int(restarts)
        self._dist: OrderedDict[tuple, list[float]] = OrderedDict()

    # -- maps ----------------------------------------------------------------------------

    def distances(self, w: LbfWorld, target: int, blocked: np.ndarray) -> list[float]:
        """Grid steps from every cell to ``target`` around the food cells (others ignored), cached.

        :return: distance per flat cell (``inf``: unreachable)
        """
        key = (w.n_rows, w.n_cols, target, blocked.tobytes())
        hit = self._dist.get(key)
        if hit is not None:
            self._dist.move_to_end(key)
            return hit
        dist = [INF] * (w.n_rows * w.n_cols)
        dist[target] = 0
        queue = deque([target])
        while queue:
            cell = queue.popleft()
            r, c = divmod(cell, w.n_cols)
            for dr, dc in MOVES.values():
                nr, nc = r + dr, c + dc
                if 0 <= nr < w.n_rows and 0 <= nc < w.n_cols:
                    n = nr * w.n_cols + nc
                    if not blocked[n] and dist[n] == INF:
                        dist[n] = dist[cell] + 1
                        queue.append(n)
        self._dist[key] = dist
        if len(self._dist) > 1024:
            self._dist.popitem(last=False)
        return dist

    def _sides(self, w: LbfWorld, blocked: np.ndarray) -> list[list[int]]:
        """Free cells next to each food item."""
        out = []
        for r, c, _ in w.food:
            cells = []
            for dr, dc in MOVES.values():
                nr, nc = r + dr, c + dc
                if 0 <= nr < w.n_rows and 0 <= nc < w.n_cols and not blocked[nr * w.n_cols + nc]:
                    cells.append(int(nr * w.n_cols + nc))
            out.append(cells)
        return out

    def allocate(self, w: LbfWorld, blocked: np.ndarray) -> tuple[list[int], list[int], list[dict[int, list[float]]]]:
        """Give each agent a food item and a cell next to it.

        :return: per agent its food index (-1: none left) and target cell, and the distance maps
            of the side cells (``maps[food][cell]``)
        """
        n = len(w.pos)
        if len(w.food) == 0:
            return [-1] * n, [w.cell(*map(int, p)) for p in w.pos], []
        sides = self._sides(w, blocked)
        maps = [{cell: self.distances(w, cell, blocked) for cell in cells} for cells in sides]
        starts = [w.cell(int(r), int(c)) for r, c in w.pos]

        # Each choice's cost is a sum over its groups, and a group's side-cell assignment depends
        # only on (food, members): n_food * 2**n distinct groups against n_food**n choices, so the
        # assignments are solved once per group (memoised), not once per choice (625 choices of
        # up to 4 groups on 15x15-4p-5f, where solving them per choice was 95% of a plan).
        costs: dict[int, np.ndarray] = {}  # per food: each agent's steps to each side cell
        solved: dict[tuple[int, tuple[int, ...]], tuple[bool, float, float, list[int], list[int]]] = {}

        def group(f: int, members: tuple[int, ...]) -> tuple[bool, float, float, list[int], list[int]]:
            """Whether the group's levels serve food ``f``, its last and total arrival, its agents and cells."""
            hit = solved.get((f, members))
            if hit is None:
                if f not in costs:
                    costs[f] = np.array([[min(maps[f][cell][s], 1e6) for cell in sides[f]] for s in starts])
                cost = costs[f][list(members)]
                rows, cols = linear_sum_assignment(cost)
                arrive = cost[rows, cols]
                # members beyond the free side cells wait where they are
                assigned = [members[r] for r in rows]
                serves = int(w.level[assigned].sum()) >= int(w.food[f, 2])
                hit = (serves, float(arrive.max()), float(arrive.sum()), assigned, [sides[f][c] for c in cols])
                solved[(f, members)] = hit
            return hit

        def groups_cost(choice: tuple[int, ...]) -> tuple[tuple[int, float, float], dict[int, tuple[list[int], list[int]]]]:
            served, together, total = 0, 0.0, 0.0
            cells_of: dict[int, tuple[list[int], list[int]]] = {}
            for f in set(choice):
                if not sides[f]:
                    return (0, INF, INF), {}
                serves, last, arrivals, assigned, cells = group(f, tuple(i for i in range(n) if choice[i] == f))
                cells_of[f] = (assigned, cells)
                if serves:
                    served += 1
                    together += last
                total += arrivals
            return (-served, together, total), cells_of

        n_food = len(w.food)
        candidates: Iterator[tuple[int, ...]]
        if n_food**n <= self.max_allocations:
            candidates = itertools.product(range(n_food), repeat=n)
        else:  # greedy: everyone to the item the whole team reaches soonest, as a fallback
            def team_time(f: int) -> float:
                return sum(min(maps[f][c][s] for c in sides[f]) if sides[f] else INF for s in starts)

            nearest = min(range(n_food), key=team_time)
            candidates = iter([(nearest,) * n])
        best_key, best_cells, best_choice = None, {}, None
        for choice in candidates:
            key, cells_of = groups_cost(choice)
            if best_key is None or key < best_key:
                best_key, best_cells, best_choice = key, cells_of, choice
        assert best_choice is not None
        food_of = list(best_choice)
        target = list(starts)
        for _f, (members, cells) in best_cells.items():
            for i, cell in zip(members, cells, strict=False):
                target[i] = cell
        return food_of, target, maps

    # -- planning --------------------------------------------------------------------

    def plan_env(self, state: np.ndarray, action_mask: np.ndarray) -> tuple[np.ndarray, dict[str, Any]]:
        """Plan one field.

        :param state: its global state
        :param action_mask: ``(n_agents, 6)``
        :return: actions ``(n_agents,)`` and ``{"food", "targets", "paths"}`` per agent
        """
        n = action_mask.shape[0]
        w = self.task.parse_state(state, n)
        n_cells = w.n_rows * w.n_cols
        blocked = np.zeros(n_cells, dtype=bool)
        for r, c, _ in w.food:
            blocked[w.cell(int(r), int(c))] = True
        food_of, target, maps = self.allocate(w, blocked)
        starts = [w.cell(int(r), int(c)) for r, c in w.pos]
        actions = np.zeros(n, dtype=np.int64)
        # a food item whose whole group stands next to it (levels adding up): load it now
        loading = set()
        for f in set(food_of) - {-1}:
            members = [i for i in range(n) if food_of[i] == f]
            fr, fc = int(w.food[f, 0]), int(w.food[f, 1])
            adjacent = [i for i in members if abs(int(w.pos[i, 0]) - fr) + abs(int(w.pos[i, 1]) - fc) == 1]
            if adjacent and int(w.level[adjacent].sum()) >= int(w.food[f, 2]):
                loading.update(adjacent)
        horizon = self.horizon or 2 * (w.n_rows + w.n_cols)
        heur = [maps[food_of[i]].get(target[i]) if food_of[i] >= 0 else None for i in range(n)]
        # loading and arrived agents first (they stay), then the nearest to their cells
        def rank(i: int) -> tuple[bool, bool, float, int]:
            h = heur[i]
            return (i not in loading, starts[i] != target[i], h[starts[i]] if h else 0.0, i)

        order = sorted(range(n), key=rank)
        best: tuple[int, list[list[int]]] | None = None
        for _ in range(self.restarts + 1):
            res = Reservations(n_cells, horizon)
            paths: list[list[int]] = [[] for _ in range(n)]
            failed = []
            for position, i in enumerate(order):
                waiting = {starts[j] for j in order[position + 1 :]}
                if i in loading or starts[i] == target[i]:
                    paths[i], found = [starts[i], starts[i]], True
                else:
                    h = heur[i]
                    if h is None:
                        h = self.distances(w, target[i], blocked)
                    paths[i], found = self._search(w, starts[i], target[i], h, blocked, res, waiting, horizon)
                if not found:
                    failed.append(i)
                res.take_path(paths[i], 2)
            if best is None or len(failed) < best[0]:
                best = (len(failed), paths)
            if not failed:
                break
            order = [failed[0]] + [j for j in order if j != failed[0]]
        assert best is not None
        paths = best[1]
        for i in range(n):
            actions[i] = LOAD if i in loading else _move(w, paths[i])
        ties = self._ties(w, actions, starts, target, heur, blocked, action_mask)
        return actions, {"food": food_of, "targets": target, "paths": paths, "failed": best[0], "ties": ties}

    def _ties(
        self, w: LbfWorld, actions: np.ndarray, starts: list[int], target: list[int], heur: list, blocked: np.ndarray,
        action_mask: np.ndarray,
    ) -> np.ndarray:  # fmt: skip
        """The moves as good as each agent's planned one: ``(n_agents, 6)`` bool, the planned action included.

        Where the planned move shortens the agent's path to its target cell by one step, every
        other available move that does so too, into a cell no agent stands in now, is as good: the
        search's tie-break picked one of them. An agent waiting on its cell next to its item for the
        rest of its group may load as well: loading short of the item's level changes nothing, and
        an agent that loads while it waits spares the group timing its loads to the step. Other
        waits, detours and loading have no ties.
        """
        n = len(actions)
        ties = np.zeros((n, len(LBF_ACTIONS.names)), dtype=bool)
        ties[np.arange(n), actions] = True
        occupied = set(starts)
        for i in range(n):
            if starts[i] == target[i]:
                if int(actions[i]) == NONE and heur[i] is not None and action_mask[i, LOAD]:
                    ties[i, LOAD] = True  # (heur: it has an item; its target cell is next to it)
                continue
            if int(actions[i]) not in MOVES:
                continue
            h = heur[i] if heur[i] is not None else self.distances(w, target[i], blocked)
            r, c = divmod(starts[i], w.n_cols)
            steps_left = h[starts[i]] - 1
            for move, (dr, dc) in MOVES.items():
                nr, nc = r + dr, c + dc
                if not (0 <= nr < w.n_rows and 0 <= nc < w.n_cols) or not action_mask[i, move]:
                    continue
                cell = nr * w.n_cols + nc
                if not blocked[cell] and cell not in occupied and h[cell] == steps_left:
                    ties[i, move] = True
        return ties

    def _search(
        self, w: LbfWorld, start: int, goal: int, h: list[float], blocked: np.ndarray, res: Reservations,
        waiting: set[int], horizon: int,
    ) -> tuple[list[int], bool]:  # fmt: skip
        n_cols, n_rows = w.n_cols, w.n_rows

        def successors(cell: int, t: int) -> list[int]:
            out = [cell] if res.free(cell, t + 1) and not (t == 0 and cell in waiting) else []
            r, c = divmod(cell, n_cols)
            for dr, dc in MOVES.values():
                nr, nc = r + dr, c + dc
                if 0 <= nr < n_rows and 0 <= nc < n_cols:
                    nxt = nr * n_cols + nc
                    if not blocked[nxt] and res.free(nxt, t + 1) and not (t == 0 and nxt in waiting):
                        out.append(nxt)
            return out

        def arrived(cell: int, t: int) -> bool:
            return cell == goal and res.settled(cell, t)

        return spacetime_astar(start, successors, h.__getitem__, arrived, horizon, self.max_expansions)


def _move(w: LbfWorld, path: list[int]) -> int:
    """The LBF action from ``path[0]`` to ``path[1]``."""
    if len(path) < 2 or path[1] == path[0]:
        return NONE
    (r0, c0), (r1, c1) = divmod(path[0], w.n_cols), divmod(path[1], w.n_cols)
    return {v: k for k, v in MOVES.items()}[(r1 - r0, c1 - c0)]
