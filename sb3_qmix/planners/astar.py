"""Multi-agent expert: Hungarian goal assignment + prioritised space-time A* on a grid.

Per environment and step:

1. assign agents to landmarks with the Hungarian method (:func:`hungarian_assignment`);
2. plan the agents one after another (nearest to its goal first) with space-time A*
   on a fixed grid over the world bounds; each planned path is written into a
   reservation table (as in cooperative A*, Silver 2005) with the agent inflated to the
   collision distance, and later agents pay a penalty for entering reserved cells;
3. turn each path into a discrete action with the env's momentum in mind: predict, for
   every action, where the agent will be over the next few steps (action now, coasting
   after) and take the action whose predicted positions track the planned path best.

Grid convention (the paper's code had it transposed): cell ``(ix, iy)`` covers world
``x`` in ``[lo + ix * h, lo + (ix + 1) * h)`` and ``y`` likewise; its flat index is
``ix * G + iy``. Moving +x is action 2 (right), -x action 1 (left), -y 3 (down), +y 4 (up).
"""

from __future__ import annotations

import heapq
import math

import numpy as np

from sb3_qmix.planners.base import BasePlanner, masked_argmin
from sb3_qmix.planners.greedy import assigned_goals
from sb3_qmix.planners.tasks import TaskLike, WorldView


def nearest_landmarks(view: WorldView) -> np.ndarray:
    """Each agent's nearest landmark, whatever the others aim at (the paper's single-agent goals).

    :param view: the world view
    :return: goal positions, shape (n_envs, n_agents, 2)
    """
    dist = np.linalg.norm(view.agent_pos[:, :, None] - view.landmark_pos[:, None], axis=-1)  # (E, N, L)
    return np.take_along_axis(view.landmark_pos, dist.argmin(axis=-1)[..., None], axis=1)


class AStarPlanner(BasePlanner):
    """Prioritised space-time A* over a grid, with momentum-aware action selection.

    :param task: task adapter, its name, or an env to look it up from
    :param bounds: ``(lo, hi)`` world extent of the grid along both axes; positions
        outside are clamped to the border cells. simple_spread spawns everything in [-1, 1]
    :param cell_size: grid resolution (world units per cell)
    :param horizon: length of the reservation table in ticks (one tick = one cell move);
        later ticks are treated as the final, static layout
    :param margin: extra clearance added to the collision distance (twice the agent
        radius) when reserving cells around planned agents
    :param conflict_penalty: extra cost of entering a reserved cell; finite so that an
        agent that already overlaps another still gets a path out, never a failure
    :param max_expansions: node budget per search; when spent, the path to the expanded
        node closest to the goal is used (deterministic, no random fallback)
    :param control_horizon: env steps predicted when comparing actions against the path
    :param coordinated: True (default): the multi-agent planner above. False: the paper's
        single-agent A*, every agent planned alone towards its nearest landmark, blind to the
        others (no assignment, no reservations), for the multi- vs single-agent ablation
    """

    def __init__(
        self,
        task: TaskLike = "simple_spread",
        bounds: tuple[float, float] = (-1.6, 1.6),
        cell_size: float = 0.1,
        horizon: int = 32,
        margin: float = 0.1,
        conflict_penalty: float = 5.0,
        max_expansions: int = 500,
        control_horizon: int = 3,
        coordinated: bool = True,
    ) -> None:
        super().__init__(task)
        self.coordinated = bool(coordinated)
        lo, hi = bounds
        if not hi > lo or cell_size <= 0:
            raise ValueError(f"need bounds lo < hi and cell_size > 0, got bounds={bounds}, cell_size={cell_size}")
        self.lo = float(lo)
        self.cell_size = float(cell_size)
        self.grid_size = G = int(math.ceil((hi - lo) / cell_size))
        self.horizon = int(horizon)
        self.conflict_penalty = float(conflict_penalty)
        self.max_expansions = int(max_expansions)
        self.control_horizon = int(control_horizon)
        # ticks per env step: the plan advances one cell per tick at the agents' top speed
        self.ticks_per_step = self.task.dynamics.top_speed / self.cell_size

        # neighbours of each flat cell: stay, -x, +x, -y, +y (4-connected, as the actions)
        GG = G * G
        ix, iy = np.divmod(np.arange(GG), G)
        self._ix, self._iy = ix.tolist(), iy.tolist()
        self._neighbours: list[tuple[int, ...]] = []
        for c in range(GG):
            x, y = divmod(c, G)
            cand = [c]
            cand += [c - G] if x > 0 else []
            cand += [c + G] if x < G - 1 else []
            cand += [c - 1] if y > 0 else []
            cand += [c + 1] if y < G - 1 else []
            self._neighbours.append(tuple(cand))
        self._centres = np.stack([self.lo + (ix + 0.5) * cell_size, self.lo + (iy + 0.5) * cell_size], -1)  # (GG, 2)

        # reservation table: (horizon + 1) ticks x (GG + 1) slots; the extra slot per tick is
        # a sink for footprint cells off the grid, so reserving is one fancy-index write
        self._stride = GG + 1
        radius = 2.0 * self.task.agent_radius + margin  # other agents inflated to the collision distance
        reach = int(math.ceil(radius / cell_size))
        ox, oy = np.meshgrid(np.arange(-reach, reach + 1), np.arange(-reach, reach + 1), indexing="ij")
        inside = (ox**2 + oy**2) * cell_size**2 < radius**2
        nx, ny = ix[:, None] + ox[inside][None], iy[:, None] + oy[inside][None]  # (GG, M)
        on_grid = (nx >= 0) & (nx < G) & (ny >= 0) & (ny < G)
        self._footprint = np.where(on_grid, nx * G + ny, GG)  # (GG, M) flat cells, GG = off grid
        self._tick_base = np.arange(self.horizon + 1)[:, None] * self._stride  # (T+1, 1)
        self._empty_table = bytes((self.horizon + 1) * self._stride)

    # -- grid helpers -------------------------------------------------------------------

    def cell_of(self, pos: np.ndarray) -> np.ndarray:
        """Flat grid cell of world positions.

        :param pos: positions, shape (..., 2)
        :return: flat cell indices ``ix * G + iy``, shape (...,)
        """
        idx = np.floor((np.asarray(pos) - self.lo) / self.cell_size).astype(np.int64)
        idx = np.clip(idx, 0, self.grid_size - 1)
        return idx[..., 0] * self.grid_size + idx[..., 1]

    # -- search ---------------------------------------------------------------------------

    def _search(self, start: int, goal: int, table: bytes, free_from: int) -> list[int]:
        """Space-time A* from ``start`` at tick 0 to ``goal``, staying once there.

        Written here with heapq rather than taken from a library: grid A* libraries have
        no time axis / reservation table, and the loop is short. It is the hot path, so it
        works on flat ints (key = tick * stride + cell, heap items single ints) and inlines
        the heuristic instead of calling helpers.

        :param start: flat start cell
        :param goal: flat goal cell
        :param table: reservation table as bytes (nonzero = reserved), index tick * stride + cell
        :param free_from: first tick from which ``goal`` is never reserved again
        :return: the cells visited at ticks 0, 1, ..., ending at the goal (or, if the node
            budget runs out, at the expanded cell nearest the goal)
        """
        G, T, S = self.grid_size, self.horizon, self._stride
        n_keys = (T + 1) * S
        ixs, iys, neighbours = self._ix, self._iy, self._neighbours
        gx, gy = ixs[goal], iys[goal]
        sx, sy = ixs[start] - gx, iys[start] - gy
        step, penalty = 16, int(16 * self.conflict_penalty)  # integer costs, 16 per tick
        # heap items are single ints ordered by (f, h, distance from the start-goal line, key):
        # ties go to nodes nearer the goal, then to the straight line, which gives staircase
        # paths along the diagonal instead of L-shapes
        w_line = 2 * G * G + 1
        w_h = 2 * G + 1
        h0 = abs(sx) + abs(sy)
        g_cost = {start: 0}
        parent = {start: -1}
        closed: set[int] = set()
        heap = [((step * h0 * w_h + h0) * w_line) * n_keys + start]
        best_key, best_h = start, h0
        expansions, budget = 0, self.max_expansions
        heappush, heappop = heapq.heappush, heapq.heappop
        while heap:
            key = heappop(heap) % n_keys
            if key in closed:
                continue
            closed.add(key)
            t, c = divmod(key, S)
            dx, dy = ixs[c] - gx, iys[c] - gy
            h = abs(dx) + abs(dy)
            if h == 0 and t >= free_from:
                best_key = key
                break
            if h < best_h:
                best_key, best_h = key, h
            expansions += 1
            if expansions > budget:
                break
            g_next = g_cost[key] + step
            base = (t + 1 if t < T else T) * S  # ticks past the horizon: final static layout
            for n in neighbours[c]:
                nk = base + n
                if nk in closed:
                    continue
                ng = g_next + penalty if table[nk] else g_next
                if ng < g_cost.get(nk, 1 << 62):
                    g_cost[nk] = ng
                    parent[nk] = key
                    dx, dy = ixs[n] - gx, iys[n] - gy
                    hn = abs(dx) + abs(dy)
                    line = abs(dx * sy - dy * sx)
                    heappush(heap, (((ng + step * hn) * w_h + hn) * w_line + line) * n_keys + nk)
        path = []
        key = best_key
        while key != -1:
            path.append(key % S)
            key = parent[key]
        return path[::-1]

    # -- planning ---------------------------------------------------------------------------

    def plan_paths(self, agent_pos: np.ndarray, goals: np.ndarray) -> tuple[list[list[list[int]]], np.ndarray]:
        """Plan the agents of each environment with prioritised space-time A*.

        :param agent_pos: agent positions, shape (n_envs, n_agents, 2)
        :param goals: goal positions, shape (n_envs, n_agents, 2)
        :return: ``paths[env][agent]``, the agent's flat cells per tick (index 0 = now), and
            the goal each agent finally aims at, shape (n_envs, n_agents, 2): its landmark, or
            the nearest free cell centre when agents planned earlier sit too close to it
        """
        T, S, GG = self.horizon, self._stride, self._stride - 1
        n_envs, n_agents, _ = agent_pos.shape
        starts, goal_cells = self.cell_of(agent_pos).tolist(), self.cell_of(goals).tolist()  # (E, N)
        # nearest-to-goal first: settled agents keep their spot, movers route around them
        orders = np.argsort(np.linalg.norm(goals - agent_pos, axis=-1), axis=-1, kind="stable").tolist()
        final_goals = np.array(goals, dtype=np.float64)
        paths: list[list[list[int]]] = []
        for e in range(n_envs):
            table = np.zeros((T + 1) * S, dtype=np.uint8)
            env_paths: list[list[int]] = [[] for _ in range(n_agents)]
            for rank, i in enumerate(orders[e]):
                goal, free_from = goal_cells[e][i], 0
                if not self.coordinated:  # alone on the grid: no reservations to respect or write
                    env_paths[i] = self._search(starts[e][i], goal, self._empty_table, 0)
                    continue
                if rank > 0:
                    final = table[T * S : T * S + GG]  # layout once everyone planned so far has arrived
                    if final[goal]:  # landmark crowded: aim at the nearest cell left free
                        free = np.flatnonzero(final == 0)
                        if len(free):
                            goal = int(free[np.linalg.norm(self._centres[free] - goals[e, i], axis=-1).argmin()])
                            final_goals[e, i] = self._centres[goal]
                    reserved_at = np.flatnonzero(table[goal::S])
                    free_from = min(int(reserved_at[-1]) + 1, T) if len(reserved_at) else 0
                path = self._search(starts[e][i], goal, table.tobytes() if rank > 0 else self._empty_table, free_from)
                env_paths[i] = path
                if rank < n_agents - 1:  # reserve the path's footprint for the agents after this one
                    cells = np.array((path + [path[-1]] * (T + 1))[: T + 1], dtype=np.int64)  # (T+1,)
                    table[self._tick_base + self._footprint[cells]] = 1
            paths.append(env_paths)
        return paths, final_goals

    def _plan(self, obs: np.ndarray, action_mask: np.ndarray) -> np.ndarray:
        view = self.task.parse(obs)
        goals = assigned_goals(view) if self.coordinated else nearest_landmarks(view)  # (E, N, 2)
        return self._act(view, goals, action_mask)

    def plan_assigned(self, obs: np.ndarray, action_mask: np.ndarray, assignment: np.ndarray) -> np.ndarray:
        """Execute a given allocation: plan every agent to its assigned landmark (no Hungarian).

        :param obs: per-agent observations, shape (n_envs, n_agents, obs_dim)
        :param action_mask: available actions, shape (n_envs, n_agents, n_actions)
        :param assignment: landmark index of each agent, shape (n_envs, n_agents); -1 keeps an
            agent where it is
        :return: actions, shape (n_envs, n_agents), int64, available under the mask
        :raises ValueError: if the assignment's shape or landmark indices do not fit the worlds
        """
        view = self.task.parse(obs)
        assignment = np.asarray(assignment, dtype=np.int64)
        n_landmarks = view.landmark_pos.shape[1]
        if assignment.shape != view.agent_pos.shape[:2]:
            expected = view.agent_pos.shape[:2]
            raise ValueError(f"assignment has shape {assignment.shape}, expected (n_envs, n_agents) = {expected}")
        if ((assignment < -1) | (assignment >= n_landmarks)).any():
            raise ValueError(f"assignment names landmarks outside 0..{n_landmarks - 1}: {assignment.tolist()}")
        goals = np.take_along_axis(view.landmark_pos, np.maximum(assignment, 0)[..., None], axis=1)
        goals = np.where(assignment[..., None] >= 0, goals, view.agent_pos)
        return self._act(view, goals, np.asarray(action_mask))

    def _act(self, view: WorldView, goals: np.ndarray, action_mask: np.ndarray) -> np.ndarray:
        """Plan paths to ``goals`` (n_envs, n_agents, 2) and turn them into momentum-aware actions."""
        n_envs, n_agents, _ = goals.shape
        H = self.control_horizon
        ticks = np.arange(1, H + 1) * self.ticks_per_step  # plan ticks at env steps 1..H, (H,)
        n_way = int(math.floor(ticks[-1])) + 2  # waypoints needed to interpolate at those ticks
        waypoints = np.empty((n_envs, n_agents, n_way, 2))  # (E, N, W, 2)
        paths, final_goals = self.plan_paths(view.agent_pos, goals)
        heads = [[(path + [path[-1]] * n_way)[:n_way] for path in env_paths] for env_paths in paths]  # hold the end
        waypoints[:] = self._centres[np.array(heads)]
        goal_cells = self.cell_of(final_goals).tolist()
        for e, env_paths in enumerate(paths):
            for i, path in enumerate(env_paths):
                if len(path) <= n_way and path[-1] == goal_cells[e][i]:
                    waypoints[e, i, len(path) - 1 :] = final_goals[e, i]  # end exactly on the goal, not its cell centre
        waypoints[:, :, 0] = view.agent_pos  # start from where the agent really is
        # reference positions at env steps 1..H by linear interpolation along the ticks
        k0 = np.floor(ticks).astype(np.int64)
        frac = (ticks - k0)[:, None]  # (H, 1)
        ref = waypoints[:, :, k0] * (1 - frac) + waypoints[:, :, k0 + 1] * frac  # (E, N, H, 2)
        # momentum: where each action now (then coasting) puts the agent: (H, E, N, A, 2)
        dirs = self.task.dynamics.action_dirs
        pred = self.task.dynamics.rollout(view.agent_pos[:, :, None], view.agent_vel[:, :, None], dirs, H)
        err = np.linalg.norm(pred - ref.transpose(2, 0, 1, 3)[:, :, :, None, :], axis=-1)  # (H, E, N, A)
        return masked_argmin(err.sum(axis=0), action_mask)
