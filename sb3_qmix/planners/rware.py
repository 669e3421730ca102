"""An RWARE expert: Hungarian allocation of requested shelves, space-time A* under RWARE's dynamics.

RWARE (``rware``, e.g. ``"rware:rware-tiny-2ag-v2"``): robots fetch requested shelves, carry them
to a goal cell on the bottom row (a delivery: reward 1 to the carrier, and a new shelf is
requested) and put them back on an empty shelf slot. A robot has a heading and moves with
``FORWARD`` / ``LEFT`` / ``RIGHT`` turns; ``TOGGLE_LOAD`` lifts the shelf under it or puts its
shelf down on a slot (not on a highway). An unloaded robot drives under standing shelves, a
loaded one cannot. Two robots never share a cell, nor swap cells in one step.

The planner reads the adapter's global state (:func:`sb3_qmix.envs.grid_states.rware_state`):
an agent's own observation covers only its 3x3 neighbourhood.
"""

from __future__ import annotations

from collections import OrderedDict, deque
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.optimize import linear_sum_assignment

from sb3_qmix.envs.grid_states import rware_layout
from sb3_qmix.planners.grid import GridActions, GridPlanner, GridTask, Reservations, spacetime_astar
from sb3_qmix.planners.tasks import TaskLike, register_task

NOOP, FORWARD, LEFT, RIGHT, TOGGLE_LOAD = range(5)
RWARE_ACTIONS = GridActions(("noop", "forward", "left", "right", "toggle_load"))
# headings as RWARE numbers them: UP 0 (row - 1), DOWN 1, LEFT 2 (column - 1), RIGHT 3
STEP = {0: (0, -1), 1: (0, 1), 2: (-1, 0), 3: (1, 0)}  # (dx, dy)
TURN_RIGHT = {0: 3, 3: 1, 1: 2, 2: 0}  # RWARE's clockwise order UP, RIGHT, DOWN, LEFT
TURN_LEFT = {v: k for k, v in TURN_RIGHT.items()}
INF = float("inf")


@dataclass(frozen=True)
class RwareWorld:
    """One warehouse as the planner sees it.

    :param n_rows: grid rows
    :param n_cols: grid columns
    :param pos: agent cells ``(n_agents, 2)`` as ``(x, y)`` = (column, row)
    :param heading: agent headings ``(n_agents,)``, RWARE's ``Direction`` values
    :param carrying: ``(n_agents,)`` whether each agent carries a shelf
    :param shelf: ``(n_rows, n_cols)`` a shelf (standing or carried) is in the cell
    :param requested: ``(n_rows, n_cols)`` the shelf in the cell is requested
    :param highway: ``(n_rows, n_cols)`` corridor cells (a shelf cannot be put down there)
    :param goal: ``(n_rows, n_cols)`` delivery cells
    """

    n_rows: int
    n_cols: int
    pos: np.ndarray
    heading: np.ndarray
    carrying: np.ndarray
    shelf: np.ndarray
    requested: np.ndarray
    highway: np.ndarray
    goal: np.ndarray

    def cell(self, i: int) -> int:
        """:return: flat cell ``y * n_cols + x`` of agent ``i``"""
        return int(self.pos[i, 1]) * self.n_cols + int(self.pos[i, 0])


@dataclass(frozen=True)
class _Scene:
    """What :meth:`RwarePlanner.plan_env`'s steps share about one warehouse (flat cells ``y * n_cols + x``)."""

    world: RwareWorld
    n_agents: int
    n_cells: int
    flat: dict[str, np.ndarray]  # the world's shelf / requested / highway / goal maps, flattened
    cells: list[int]  # each robot's cell
    poses: list[int]  # each robot's pose, cell * 4 + heading
    carried: np.ndarray  # (n_cells,) a robot carries a shelf there
    blocked: np.ndarray  # (n_cells,) a standing shelf: loaded robots cannot enter
    goal_cells: tuple[int, ...]
    empty_slots: tuple[int, ...]  # shelf slots with no shelf, where a carried shelf can go back
    to_goal: list[float]  # a loaded robot's steps from each pose to the nearest goal


@dataclass
class _Roles:
    """Each robot's role in :meth:`RwarePlanner.plan_env`, filled in by its steps (lists indexed by robot)."""

    roles: list[str]  # deliver, put_down, return, pick_up, fetch, idle
    targets: list[tuple[int, ...]]  # cells where the role's path may end
    dists: list[float]  # steps to the target (inf: none needed), for the planning order
    heuristics: list[list[float] | None]  # exact steps to the target from every pose


class RwareTask(GridTask):
    """RWARE's global state (see :func:`sb3_qmix.envs.grid_states.rware_state`) as a :class:`RwareWorld`."""

    name = "rware"

    def __init__(self) -> None:
        super().__init__(RWARE_ACTIONS)

    def parse_state(self, state: np.ndarray, n_agents: int) -> RwareWorld:
        """:return: the world of one env's state vector (raises ``ValueError`` for another layout)"""
        n_rows, n_cols, agents, layers = rware_layout(state, n_agents)
        return RwareWorld(
            n_rows=n_rows,
            n_cols=n_cols,
            pos=agents[:, :2].round().astype(np.int64),
            heading=agents[:, 3:7].argmax(axis=1),
            carrying=agents[:, 2] > 0.5,
            shelf=layers[0] > 0.5,
            requested=layers[1] > 0.5,
            highway=layers[2] > 0.5,
            goal=layers[3] > 0.5,
        )


register_task("rware", RwareTask)


class RwarePlanner(GridPlanner):
    """Deliver requested shelves and put them back, for every robot at once.

    Every call:

    1. Roles from the state: a robot carrying a requested shelf delivers it to the nearest goal;
       one carrying any other shelf returns it to the nearest empty shelf slot (and puts it down
       there); free robots are matched to the requested shelves still standing by the Hungarian
       method (``scipy.optimize.linear_sum_assignment``) on the exact number of steps, turns
       included, to drive to the shelf and then carry it to a goal; the rest keep out of the way.
    2. Paths: prioritised space-time A* over (cell, heading, tick) with RWARE's moves, loaded
       robots blocked by standing shelves, and reservations of the robots planned before
       (no shared cell, no swap). Robots that act in place (load / unload) and loaded robots go
       first, then the others by distance. The heuristic is the exact distance on the static map
       (breadth-first from the targets, cached per target set and shelf layout).
    3. If a robot finds no path (a dead-lock of the priorities), it is planned first on a new try,
       up to ``restarts`` times; the try with the fewest robots without a path is used.
    4. Each robot takes the first step of its path; the next call replans.

    :param task: the task adapter or its name
    :param horizon: ticks with their own reservations (``None``: ``2 * (rows + cols) + 16``)
    :param max_expansions: node budget of one robot's search
    :param hold: ticks a robot's last cell stays reserved after its path ends
    :param restarts: plans tried again with a robot that found no path moved first
    :param stay_ticks: on those tries, ticks for which robots not planned yet are assumed to stay put
    """

    def __init__(
        self,
        task: TaskLike = "rware",
        horizon: int | None = None,
        max_expansions: int = 5000,
        hold: int = 2,
        restarts: int = 2,
        stay_ticks: int = 4,
    ) -> None:
        super().__init__(task, RwareTask)
        self.restarts = int(restarts)
        self.stay_ticks = int(stay_ticks)
        self.horizon = horizon
        self.max_expansions = int(max_expansions)
        self.hold = int(hold)
        self._forward: dict[tuple[int, int], list[int]] = {}
        self._dist: OrderedDict[tuple, list[float]] = OrderedDict()

    # -- static maps ---------------------------------------------------------------------

    def forward_cells(self, n_rows: int, n_cols: int) -> list[int]:
        """:return: for each pose ``cell * 4 + heading``, the cell ``FORWARD`` leads to (-1: the wall)"""
        key = (n_rows, n_cols)
        if key not in self._forward:
            out = []
            for cell in range(n_rows * n_cols):
                y, x = divmod(cell, n_cols)
                for d in range(4):
                    nx, ny = x + STEP[d][0], y + STEP[d][1]
                    out.append(ny * n_cols + nx if 0 <= nx < n_cols and 0 <= ny < n_rows else -1)
            self._forward[key] = out
        return self._forward[key]

    def distances(self, world: RwareWorld, targets: tuple[int, ...], blocked: np.ndarray | None) -> list[float]:
        """Exact steps from every pose to the nearest target cell (any heading), others ignored.

        :param world: the warehouse
        :param targets: target cells
        :param blocked: flat cells a loaded robot cannot enter (``None``: an unloaded robot)
        :return: distance per pose ``cell * 4 + heading`` (``inf``: unreachable)
        """
        key = (world.n_rows, world.n_cols, targets, None if blocked is None else blocked.tobytes())
        hit = self._dist.get(key)
        if hit is not None:
            self._dist.move_to_end(key)
            return hit
        self.forward_cells(world.n_rows, world.n_cols)
        n_cols = world.n_cols
        dist = [INF] * (world.n_rows * n_cols * 4)
        queue: deque[int] = deque()
        for cell in targets:
            for d in range(4):
                dist[cell * 4 + d] = 0
                queue.append(cell * 4 + d)
        while queue:
            pose = queue.popleft()
            cell, d = divmod(pose, 4)
            k = dist[pose] + 1
            for prev_d in (TURN_LEFT[d], TURN_RIGHT[d]):  # turned into heading d
                prev = cell * 4 + prev_d
                if dist[prev] == INF:
                    dist[prev] = k
                    queue.append(prev)
            if blocked is not None and blocked[cell]:
                continue  # a loaded robot cannot drive into this cell
            y, x = divmod(cell, n_cols)
            px, py = x - STEP[d][0], y - STEP[d][1]  # drove forward into cell with heading d
            if 0 <= px < n_cols and 0 <= py < world.n_rows:
                prev = (py * n_cols + px) * 4 + d
                if dist[prev] == INF:
                    dist[prev] = k
                    queue.append(prev)
        self._dist[key] = dist
        if len(self._dist) > 256:
            self._dist.popitem(last=False)
        return dist

    # -- planning ---------------------------------------------------------------------

    def plan_env(self, state: np.ndarray, action_mask: np.ndarray) -> tuple[np.ndarray, dict[str, Any]]:
        """Plan one warehouse.

        :param state: its global state
        :param action_mask: ``(n_agents, 5)``; RWARE has no masks, so all ones
        :return: actions ``(n_agents,)`` and ``{"roles", "targets", "paths"}`` per agent
        """
        n_agents = action_mask.shape[0]
        scene = self._scene(state, n_agents)
        # The steps of the class docstring: 1. roles, of the loaded robots and then of the free ones
        roles = self._carrier_roles(scene)
        self._assign_shelves(scene, roles)
        n_failed, paths = self._plan_paths(scene, roles)  # 2. and 3. paths, tried again on a dead-lock
        actions = np.array(  # 4. each robot's first step
            [TOGGLE_LOAD if roles.roles[i] in ("pick_up", "put_down") else _first_action(paths[i]) for i in range(n_agents)],
            dtype=np.int64,
        )
        return actions, {"roles": roles.roles, "targets": roles.targets, "paths": paths, "failed": n_failed}

    def _scene(self, state: np.ndarray, n_agents: int) -> _Scene:
        """:return: the warehouse of ``state`` with the flat maps the planning steps share"""
        w = self.task.parse_state(state, n_agents)
        n_cells = w.n_rows * w.n_cols
        flat = {name: getattr(w, name).reshape(-1) for name in ("shelf", "requested", "highway", "goal")}
        cells = [w.cell(i) for i in range(n_agents)]
        poses = [cells[i] * 4 + int(w.heading[i]) for i in range(n_agents)]
        carried = np.zeros(n_cells, dtype=bool)
        carried[[cells[i] for i in range(n_agents) if w.carrying[i]]] = True
        blocked = flat["shelf"] & ~carried  # standing shelves stop loaded robots
        goal_cells = tuple(int(c) for c in np.flatnonzero(flat["goal"]))
        empty_slots = tuple(int(c) for c in np.flatnonzero(~flat["highway"] & ~flat["shelf"]))
        to_goal = self.distances(w, goal_cells, blocked)
        return _Scene(w, n_agents, n_cells, flat, cells, poses, carried, blocked, goal_cells, empty_slots, to_goal)

    def _carrier_roles(self, scene: _Scene) -> _Roles:
        """:return: the roles of the robots carrying a shelf (deliver, put down, return); the others' are empty"""
        w, flat, cells, n_agents = scene.world, scene.flat, scene.cells, scene.n_agents
        roles = _Roles([""] * n_agents, [()] * n_agents, [INF] * n_agents, [None] * n_agents)
        for i in range(n_agents):
            if not w.carrying[i]:
                continue
            if flat["requested"][cells[i]]:
                roles.roles[i], roles.targets[i], roles.heuristics[i] = "deliver", scene.goal_cells, scene.to_goal
            elif not flat["highway"][cells[i]]:
                roles.roles[i], roles.targets[i] = "put_down", (cells[i],)  # on an empty slot: put it down here
            else:
                roles.roles[i], roles.targets[i] = "return", scene.empty_slots
                roles.heuristics[i] = self.distances(w, scene.empty_slots, scene.blocked)
            heuristic = roles.heuristics[i]
            if heuristic is not None:
                roles.dists[i] = heuristic[scene.poses[i]]
        return roles

    def _assign_shelves(self, scene: _Scene, roles: _Roles) -> None:
        """Match the free robots to the requested standing shelves (Hungarian method); the rest idle."""
        w, cells, poses = scene.world, scene.cells, scene.poses
        free = [i for i in range(scene.n_agents) if not w.carrying[i]]
        shelves = [int(c) for c in np.flatnonzero(scene.flat["requested"] & scene.flat["shelf"] & ~scene.carried)]
        if free and shelves:
            cost = np.full((len(free), len(shelves)), 1e6)
            for s, cell in enumerate(shelves):
                fetch = self.distances(w, (cell,), None)
                carry = min(scene.to_goal[cell * 4 + d] for d in range(4))
                for r, i in enumerate(free):
                    cost[r, s] = min(fetch[poses[i]] + 1 + carry, 1e6)
            rows, cols = linear_sum_assignment(cost)
            for r, s in zip(rows, cols, strict=False):
                i, cell = free[r], shelves[s]
                if cells[i] == cell:
                    roles.roles[i], roles.targets[i] = "pick_up", (cell,)
                else:
                    roles.roles[i], roles.targets[i] = "fetch", (cell,)
                    heuristic = roles.heuristics[i] = self.distances(w, (cell,), None)
                    roles.dists[i] = heuristic[poses[i]]
        for i in free:
            if not roles.roles[i]:
                roles.roles[i] = "idle"

    def _plan_paths(self, scene: _Scene, roles: _Roles) -> tuple[int, list[list[int]]]:
        """Prioritised space-time A* for every robot, tried again with a robot that found no path first.

        :return: the number of robots without a path in the best try, and its paths (poses per tick)
        """
        w, cells, poses, n_agents, role = scene.world, scene.cells, scene.poses, scene.n_agents, roles.roles
        horizon = self.horizon or 2 * (w.n_rows + w.n_cols) + 16
        in_place = [i for i in range(n_agents) if role[i] in ("pick_up", "put_down")]
        loaded = sorted((i for i in range(n_agents) if role[i] in ("deliver", "return")), key=lambda i: (roles.dists[i], i))
        fetching = sorted((i for i in range(n_agents) if role[i] == "fetch"), key=lambda i: (roles.dists[i], i))
        idle = [i for i in range(n_agents) if role[i] == "idle"]
        order = in_place + loaded + fetching + idle
        fwd = self.forward_cells(w.n_rows, w.n_cols)
        best: tuple[int, list[list[int]]] | None = None
        # Prioritised planning can dead-lock (two loaded robots head-on in a corridor, each plan
        # assuming the other steps aside): when a robot finds no path, plan again with it first,
        # and with robots not planned yet assumed to stay put for longer, so the first plan
        # leaves them time to back away.
        for attempt in range(self.restarts + 1):
            stay = 1 if attempt == 0 else self.stay_ticks
            res = Reservations(scene.n_cells, horizon)
            paths: list[list[int]] = [[] for _ in range(n_agents)]
            failed = []
            for rank, i in enumerate(order):
                waiting = {cells[j] for j in order[rank + 1 :]}
                if role[i] in ("pick_up", "put_down"):
                    paths[i], found = [poses[i], poses[i]], True
                else:
                    paths[i], found = self._search(
                        poses[i], role[i], roles.targets[i], roles.heuristics[i], bool(w.carrying[i]), scene.blocked,
                        res, waiting, stay, fwd, scene.goal_cells, horizon,
                    )  # fmt: skip
                if not found:
                    failed.append(i)
                res.take_path([p // 4 for p in paths[i]], self.hold)
            if best is None or len(failed) < best[0]:
                best = (len(failed), paths)
            if not failed:
                break
            order = [failed[0]] + [j for j in order if j != failed[0]]
        assert best is not None
        return best

    def _search(
        self,
        start: int,
        role: str,
        targets: tuple[int, ...],
        heuristic: list[float] | None,
        loaded: bool,
        blocked: np.ndarray,
        res: Reservations,
        waiting: set[int],
        stay: int,
        fwd: list[int],
        goal_cells: tuple[int, ...],
        horizon: int,
    ) -> tuple[list[int], bool]:
        def successors(pose: int, t: int) -> list[int]:
            cell, d = divmod(pose, 4)
            out = []
            early = t < stay  # robots not planned yet may still stand in their cells at tick t + 1
            if res.free(cell, t + 1) and not (early and cell in waiting):
                out += [pose, cell * 4 + TURN_LEFT[d], cell * 4 + TURN_RIGHT[d]]
            nxt = fwd[pose]
            if (
                nxt >= 0
                and not (loaded and blocked[nxt])
                and res.free(nxt, t + 1)
                and not (early and nxt in waiting)
                and not res.swap(cell, nxt, t)
            ):
                out.append(nxt * 4 + d)
            return out

        if role == "idle":  # any cell where nobody needs to pass, off the delivery cells
            goal_set = set(goal_cells)
            return spacetime_astar(
                start, successors, lambda p: 0.0,
                lambda p, t: p // 4 not in goal_set and res.settled(p // 4, t), horizon, self.max_expansions,
            )  # fmt: skip
        target_set = set(targets)
        assert heuristic is not None
        return spacetime_astar(
            start, successors, heuristic.__getitem__,
            lambda p, t: p // 4 in target_set and res.settled(p // 4, t), horizon, self.max_expansions,
        )  # fmt: skip


def _first_action(path: list[int]) -> int:
    """The RWARE action that takes a robot from ``path[0]`` to ``path[1]``."""
    if len(path) < 2 or path[1] == path[0]:
        return NOOP
    (c0, d0), (c1, d1) = divmod(path[0], 4), divmod(path[1], 4)
    if c1 != c0:
        return FORWARD
    return RIGHT if TURN_RIGHT[d0] == d1 else LEFT
