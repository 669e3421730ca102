"""A batched numpy re-implementation of RWARE (``rware`` 2.0 ``Warehouse``) as an SB3 ``VecEnv``.

Steps ``n_envs`` warehouses at once and exposes exactly the spaces, observations, rewards,
infos and episode ends of ``make_ma_vec_env("rware:<id>", vectorized=False)`` (``DummyVecEnv``
of :class:`~sb3_qmix.envs.ParallelEnvAdapter` over :class:`~sb3_qmix.envs.gymma.GymmaParallelEnv`),
without rware's per-robot Python objects and its networkx graph per step.

Grid layout, shelves, request queue, carrying rules, rewards, the flattened observation and the
initial-state distribution follow ``rware/warehouse.py`` line by line; the collision rule is
:mod:`sb3_qmix.envs.rware_moves`. Variants it does not cover (image or dict observations,
messages, custom layouts, rendering) are refused by :func:`rware_port_problem`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from gymnasium import spaces

from sb3_qmix.envs.batched_vec_env import BatchedVecEnv, DictObs, DictStepReturn, is_int, registered_spec
from sb3_qmix.envs.entities import find_entity_layout
from sb3_qmix.envs.grid_states import RWARE_HEADER, RWARE_LAYERS, RWARE_PER_AGENT, rware_state_dim
from sb3_qmix.envs.rware_moves import resolve_moves

__all__ = ["VecRware", "rware_port_kwargs", "rware_port_problem"]

NOOP, FORWARD, LEFT, RIGHT, TOGGLE_LOAD = range(5)
_N_ACTIONS = 5
# Direction values: UP 0, DOWN 1, LEFT 2, RIGHT 3, as (dx, dy).
_DX = np.array([0, 0, -1, 1])
_DY = np.array([-1, 1, 0, 0])
# Agent.req_direction turns along [UP, RIGHT, DOWN, LEFT].
_TURN_LEFT = np.array([2, 3, 1, 0])  # UP->LEFT, DOWN->RIGHT, LEFT->DOWN, RIGHT->UP
_TURN_RIGHT = np.array([3, 2, 0, 1])  # UP->RIGHT, DOWN->LEFT, LEFT->UP, RIGHT->DOWN
_EYE4 = np.eye(4, dtype=np.float32)  # row 0 is also what an empty sensor cell shows: [1, 0, 0, 0]
_REWARD_NAMES = ("GLOBAL", "INDIVIDUAL", "TWO_STAGE")  # rware.warehouse.RewardType values 0, 1, 2

# Warehouse.__init__ arguments and their defaults; ``None`` defaults of rware are kept.
_DEFAULTS: dict[str, Any] = {
    "shelf_columns": 3,
    "column_height": 8,
    "shelf_rows": 1,
    "n_agents": 2,
    "msg_bits": 0,
    "sensor_range": 1,
    "request_queue_size": 2,
    "max_inactivity_steps": None,
    "max_steps": 500,
    "reward_type": "INDIVIDUAL",
    "layout": None,
    "observation_type": "FLATTENED",
    "normalised_coordinates": False,
}
# Accepted and without effect on flattened observations (or on a gymnasium.make call).
_IGNORED = ("image_observation_layers", "image_observation_directional", "disable_env_checker")


def _enum_name(value: Any, enum_name: str, names_ok: bool) -> str | None:
    # rware compares with its Enum members, so a plain string or int there means something else to it
    # (a string observation_type gives dict observations, a string reward_type no rewards at all).
    if isinstance(value, str):
        return value if names_ok else None
    name = getattr(value, "name", None)
    return name if type(value).__name__ == enum_name and isinstance(name, str) else None


def rware_port_problem(kwargs: Mapping[str, Any], names_ok: bool = False) -> str | None:
    """Why :class:`VecRware` cannot reproduce a ``Warehouse`` built with these arguments.

    :param kwargs: ``Warehouse`` keyword arguments (a registered id's kwargs merged with the user's).
    :param names_ok: accept ``reward_type`` and ``observation_type`` as names (``"GLOBAL"``), as
        :class:`VecRware` does; rware itself needs its ``RewardType`` / ``ObservationType`` members.
    :return: ``None`` when the port covers them, else a sentence naming the argument.
    """
    unknown = sorted(set(kwargs) - set(_DEFAULTS) - set(_IGNORED) - {"render_mode"})
    if unknown:
        return f"the arguments {unknown} are not covered by VecRware"
    kw = {**_DEFAULTS, **kwargs}
    if kw.get("render_mode") is not None:
        return "VecRware does not render (render_mode must be None)"
    if kw["layout"]:
        return "custom layouts (layout=...) are not covered"
    obs_given = "observation_type" in kwargs
    if _enum_name(kw["observation_type"], "ObservationType", names_ok or not obs_given) != "FLATTENED":
        return f"observation_type={kw['observation_type']!r} is not covered (only ObservationType.FLATTENED)"
    if kw["msg_bits"] != 0:
        return f"msg_bits={kw['msg_bits']} (communication) is not covered (only msg_bits=0)"
    reward = kw["reward_type"]
    if _enum_name(reward, "RewardType", names_ok or "reward_type" not in kwargs) not in _REWARD_NAMES:
        return f"reward_type={reward!r} is not a member of rware's RewardType"
    for name in ("shelf_columns", "column_height", "shelf_rows", "n_agents", "request_queue_size"):
        if not is_int(kw[name]) or kw[name] < (0 if name == "request_queue_size" else 1):
            return f"{name}={kw[name]!r} must be a positive integer"
    if kw["shelf_columns"] % 2 != 1:
        return f"shelf_columns={kw['shelf_columns']} must be odd (rware asserts it)"
    if not is_int(kw["sensor_range"]) or kw["sensor_range"] < 0:
        return f"sensor_range={kw['sensor_range']!r} must be a non-negative integer"
    for name in ("max_steps", "max_inactivity_steps"):
        if kw[name] is not None and (not is_int(kw[name]) or kw[name] < 0):
            return f"{name}={kw[name]!r} must be None or a non-negative integer"
    if not isinstance(kw["normalised_coordinates"], (bool, np.bool_)):
        return f"normalised_coordinates={kw['normalised_coordinates']!r} must be a bool"
    return None


def rware_port_kwargs(gym_id: str, env_kwargs: Mapping[str, Any] | None = None) -> dict[str, Any] | None:
    """The ``Warehouse`` arguments of a registered rware id with the user's overrides.

    :param gym_id: e.g. ``"rware-tiny-2ag-v2"`` or ``"rware:rware-tiny-2ag-v2"``.
    :param env_kwargs: the user's keyword arguments (as given to ``gymnasium.make``).
    :return: the merged arguments, or ``None`` when the id is not an rware ``Warehouse``.
    """
    spec = registered_spec(gym_id, "rware", "rware.warehouse:Warehouse")
    if spec is None:
        return None
    return {**dict(spec.kwargs), **dict(env_kwargs or {})}


class VecRware(BatchedVecEnv):
    """``n_envs`` RWARE warehouses (rware 2.0, flattened observations) stepped as one numpy batch.

    Spaces (identical to ``ParallelEnvAdapter`` around ``GymmaParallelEnv(gymnasium.make(id))``),
    with ``K = (2 * sensor_range + 1) ** 2`` sensor cells and ``obs_dim = 8 + 7 * K``:

    - observation: ``Dict(obs=Box((n_agents, obs_dim)), state=Box((state_dim,)), action_mask=MultiBinary((n_agents, 5)))``;
      ``obs[i]`` is rware's flattened observation of robot ``i`` ``[x, y, carrying, direction
      one-hot 4, on_highway]`` then per sensor cell (row-major) ``[has_agent, its direction one-hot
      4 (UP for an empty cell), has_shelf, shelf_requested]``; ``state`` is
      :func:`~sb3_qmix.envs.grid_states.rware_state`; the mask is all ones.
    - action: ``MultiDiscrete([5] * n_agents)`` (NOOP, FORWARD, LEFT, RIGHT, TOGGLE_LOAD).
    - reward: the ``"sum"`` (or ``"mean"``) of the robots' rewards, which are in
      ``info["agent_rewards"]`` (``(n_agents,)`` float32).

    Episodes end when rware's ``done`` would be set (``max_steps`` steps, or
    ``max_inactivity_steps`` steps without a delivery), reported as truncations the way
    ``GymmaParallelEnv`` does: ``info["TimeLimit.truncated"] = True`` and
    ``info["terminal_observation"]``, then the world is reset automatically.

    Seeding: every world owns a ``numpy.random.Generator`` (``gymnasium.utils.seeding.np_random``)
    and makes rware's draws with the same calls in the same order (robot cells, headings, the
    request queue at reset; one draw per delivery), so world ``i`` seeded with ``s + i`` replays
    ``Warehouse.reset(seed=s + i)`` and the unseeded resets after it.

    :param n_envs: number of warehouses.
    :param shelf_columns: rware's ``shelf_columns`` (odd).
    :param column_height: rware's ``column_height``.
    :param shelf_rows: rware's ``shelf_rows``.
    :param n_agents: robots per warehouse.
    :param msg_bits: must be 0 (messages are not covered).
    :param sensor_range: cells seen in each direction.
    :param request_queue_size: shelves requested at a time.
    :param max_inactivity_steps: end an episode after this many steps without a delivery (``None``: never).
    :param max_steps: episode length (``None``: no limit).
    :param reward_type: a ``rware.RewardType`` or its name (``"GLOBAL"``, ``"INDIVIDUAL"``, ``"TWO_STAGE"``).
    :param layout: must be ``None`` (custom layouts are not covered).
    :param observation_type: must be ``ObservationType.FLATTENED``.
    :param normalised_coordinates: own coordinates divided by ``(cols - 1, rows - 1)``, as rware.
    :param reward_aggregation: ``"sum"`` or ``"mean"`` of the robots' rewards.
    :param seed: seed of world 0 (world ``i`` gets ``seed + i``); ``None`` for random seeds.
    :param gym_id: the registered id, kept in ``metadata["gym_id"]``.
    :param kwargs: other ``Warehouse`` arguments; image-observation settings are accepted and unused.
    :raises ValueError: for a variant the port does not cover (use ``vectorized=False``).
    """

    actions_fix = "pass 0 (noop), 1 (forward), 2 (left), 3 (right) or 4 (toggle load)."
    render_fix = (
        "build the original env to look at episodes, e.g. "
        "make_ma_vec_env('rware:rware-tiny-2ag-v2', vectorized=False, env_kwargs=dict(render_mode='rgb_array'))."
    )

    def __init__(
        self,
        n_envs: int = 8,
        shelf_columns: int = 3,
        column_height: int = 8,
        shelf_rows: int = 1,
        n_agents: int = 2,
        msg_bits: int = 0,
        sensor_range: int = 1,
        request_queue_size: int = 2,
        max_inactivity_steps: int | None = None,
        max_steps: int | None = 500,
        reward_type: Any = "INDIVIDUAL",
        layout: str | None = None,
        observation_type: Any = "FLATTENED",
        normalised_coordinates: bool = False,
        reward_aggregation: str = "sum",
        seed: int | None = None,
        gym_id: str | None = None,
        **kwargs: Any,
    ) -> None:
        self._check_args(n_envs, reward_aggregation, seed)
        given = dict(
            shelf_columns=shelf_columns, column_height=column_height, shelf_rows=shelf_rows, n_agents=n_agents,
            msg_bits=msg_bits, sensor_range=sensor_range, request_queue_size=request_queue_size,
            max_inactivity_steps=max_inactivity_steps, max_steps=max_steps, reward_type=reward_type, layout=layout,
            observation_type=observation_type, normalised_coordinates=normalised_coordinates, **kwargs,
        )  # fmt: skip
        problem = rware_port_problem(given, names_ok=True)
        if problem is not None:
            raise ValueError(
                f"VecRware cannot reproduce this RWARE variant: {problem}. "
                "Fix: build the original env with make_ma_vec_env('rware:<id>', vectorized=False)."
            )
        n = int(n_agents)
        self.n_agents = n
        self.n_actions = _N_ACTIONS
        self.sensor_range = r = int(sensor_range)
        self.request_queue_size = int(request_queue_size)
        self.max_steps = int(max_steps) if max_steps else None
        self.max_inactivity_steps = int(max_inactivity_steps) if max_inactivity_steps else None
        self.max_episode_length = self.max_steps  # what the adapter reads (the inactivity cut is no fixed length)
        reward_name = _enum_name(reward_type, "RewardType", names_ok=True)
        self.reward_type = str(reward_name)
        self.normalised_coordinates = bool(normalised_coordinates)
        self.reward_aggregation = reward_aggregation
        self.possible_agents = [f"agent_{i}" for i in range(n)]
        highway = self._build_layout(shelf_columns, column_height, shelf_rows, request_queue_size)

        self.obs_dim = 8 + 7 * (2 * r + 1) ** 2
        self.state_dim = rware_state_dim(n, *self.grid_size)
        observation_space = self._agents_observation_space(self.obs_dim, self.state_dim)
        super().__init__(int(n_envs), observation_space, spaces.MultiDiscrete([_N_ACTIONS] * n), seed)
        self.metadata = {**self.metadata, "name": "rware", "gym_id": gym_id}
        self.entity_layout = find_entity_layout(self, self.obs_dim, n)  # what ParallelEnvAdapter finds
        self._build_padded_grids(highway)
        self._allocate_world_state()
        self._build_state_constants(highway)
        self._build_move_tables()

    # ------------------------------------------------------------------ construction
    def _build_layout(self, shelf_columns: int, column_height: int, shelf_rows: int, request_queue_size: int) -> np.ndarray:
        """Build the grid's highways, goals and shelf homes (``Warehouse._make_layout_from_params``); check the queue fits.

        :return: ``(H, W)`` bool, the highway cells.
        """
        H, W = (column_height + 1) * shelf_rows + 2, 3 * shelf_columns + 1
        self.grid_size = (H, W)
        ys, xs = np.indices((H, W))
        highway = (
            (xs % 3 == 0)
            | (ys % (column_height + 1) == 0)
            | (ys == H - 1)
            | ((ys > H - (column_height + 3)) & ((xs == W // 2 - 1) | (xs == W // 2)))
        )
        self.highways = highway.astype(np.uint8)  # (H, W)
        self.goals = [(W // 2 - 1, H - 1), (W // 2, H - 1)]  # (x, y), rware's order
        shelf_y, shelf_x = np.nonzero(~highway)  # row-major: rware's shelf ids 1..S
        self.n_shelves = S = shelf_x.size
        if self.request_queue_size > S:
            raise ValueError(
                f"request_queue_size={request_queue_size} exceeds the {S} shelves of this warehouse. "
                "Fix: request at most as many shelves as there are."
            )
        self._home_x, self._home_y = shelf_x.astype(np.int64), shelf_y.astype(np.int64)
        return highway

    def _build_padded_grids(self, highway: np.ndarray) -> None:
        """Build the per-world flat grids, padded by the sensor range, and the sensor window's offsets."""
        H, W = self.grid_size
        r, E = self.sensor_range, self.num_envs
        # Grids padded by the sensor range, flattened per world: cell (x, y) is (y + r) * Wp + x + r.
        self._Hp, self._Wp = H + 2 * r, W + 2 * r
        self._cells = self._Hp * self._Wp
        self._base = (np.arange(E) * self._cells)[:, None]  # (E, 1) offset of each world in the flat grids
        self._agent_grid = np.zeros((E, self._cells), dtype=np.int64)  # robot id (1-based) or 0
        self._shelf_grid = np.zeros((E, self._cells), dtype=np.int64)  # shelf id (1-based) or 0
        self._highway_pad = np.zeros((self._Hp, self._Wp), dtype=bool)
        self._highway_pad[r : r + H, r : r + W] = highway
        self._highway_flat = self._highway_pad.reshape(-1)
        dy, dx = np.divmod(np.arange((2 * r + 1) ** 2), 2 * r + 1)
        self._window = (dy - r) * self._Wp + (dx - r)  # (K,) sensor cells, row-major like rware's slice

    def _allocate_world_state(self) -> None:
        """Allocate the robots', shelves' and episodes' state arrays of every world."""
        E, n, S = self.num_envs, self.n_agents, self.n_shelves
        self._x = np.zeros((E, n), dtype=np.int64)
        self._y = np.zeros((E, n), dtype=np.int64)
        self._dir = np.zeros((E, n), dtype=np.int64)
        self._carry = np.zeros((E, n), dtype=np.int64)  # carried shelf id or 0
        self._delivered = np.zeros((E, n), dtype=bool)  # Agent.has_delivered (TWO_STAGE)
        self._shelf_x = np.zeros((E, S + 1), dtype=np.int64)  # column 0 unused (id 0 = no shelf)
        self._shelf_y = np.zeros((E, S + 1), dtype=np.int64)
        self._queue = np.zeros((E, self.request_queue_size), dtype=np.int64)  # requested shelf ids, rware's order
        self._requested = np.zeros((E, S + 1), dtype=bool)  # column 0 stays False
        self._steps = np.zeros(E, dtype=np.int64)
        self._inactive = np.zeros(E, dtype=np.int64)
        self._mask = np.ones((E, n, _N_ACTIONS), dtype=np.int8)

    def _build_state_constants(self, highway: np.ndarray) -> None:
        """Build the constant parts of the global state (size, highways, goals) and the goal and inner cells."""
        H, W = self.grid_size
        r, n = self.sensor_range, self.n_agents
        self._state_const = np.zeros(self.state_dim, dtype=np.float32)
        self._state_const[0], self._state_const[1] = H, W
        layers = self._state_const[RWARE_HEADER + RWARE_PER_AGENT * n :].reshape(len(RWARE_LAYERS), H, W)
        layers[2] = highway
        for gx, gy in self.goals:
            layers[3, gy, gx] = 1.0
        self._goal_cells = [(gy + r) * self._Wp + gx + r for gx, gy in self.goals]
        self._inner = np.add.outer(np.arange(r, r + H) * self._Wp, np.arange(r, r + W)).reshape(-1)  # (H*W,)

    def _build_move_tables(self) -> None:
        """Build each padded cell's coordinates and FORWARD targets, and the lookup tables' row offsets."""
        H, W = self.grid_size
        r, E, n, S = self.sensor_range, self.num_envs, self.n_agents, self.n_shelves
        # Per padded cell: its (x, y) and the cell FORWARD reaches in each direction (clamped to the grid,
        # as Agent.req_location does).
        cy, cx = np.divmod(np.arange(self._cells), self._Wp)
        self._cell_x, self._cell_y = cx - r, cy - r
        fx = np.clip(self._cell_x[:, None] + _DX, 0, W - 1)
        fy = np.clip(self._cell_y[:, None] + _DY, 0, H - 1)
        self._forward_cell = self._cell(fx, fy)  # (cells, 4)
        # Row offsets into flattened (E, n + 1) and (E, S + 1) lookup tables (index 0: no robot / shelf).
        self._rows_agents = (np.arange(E) * (n + 1))[:, None]
        self._rows_shelves = (np.arange(E) * (S + 1))[:, None]

    # ------------------------------------------------------------------ simulation
    def _cell(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return (y + self.sensor_range) * self._Wp + x + self.sensor_range

    def _reset_worlds(self, env_indices: Sequence[int] | np.ndarray) -> None:
        """New episodes in some worlds, drawing as ``Warehouse.reset`` does.

        :param env_indices: worlds to reset.
        """
        H, W = self.grid_size
        n, S = self.n_agents, self.n_shelves
        for e in env_indices:
            rng = self._rngs[e]
            locs = rng.choice(np.arange(H * W), size=n, replace=False)
            y, x = np.unravel_index(locs, (H, W))
            self._x[e], self._y[e] = x, y
            self._dir[e] = rng.choice(4, size=n)  # choice over the 4 Direction members
            self._queue[e] = rng.choice(S, size=self.request_queue_size, replace=False) + 1
        idx = np.asarray(env_indices, dtype=np.int64)
        self._carry[idx] = 0
        self._delivered[idx] = False
        self._shelf_x[idx, 1:] = self._home_x
        self._shelf_y[idx, 1:] = self._home_y
        self._requested[idx] = False
        self._requested[idx[:, None], self._queue[idx]] = True
        self._steps[idx] = 0
        self._inactive[idx] = 0
        self._agent_grid[idx] = 0
        self._shelf_grid[idx] = 0
        rows = idx[:, None]
        self._shelf_grid[rows, self._cell(self._shelf_x[idx, 1:], self._shelf_y[idx, 1:])] = np.arange(1, S + 1)
        self._agent_grid[rows, self._cell(self._x[idx], self._y[idx])] = np.arange(1, self.n_agents + 1)

    def _observe(self) -> DictObs:
        """The observation batch of the current state.

        :return: ``{"obs": (E, n, obs_dim), "state": (E, state_dim), "action_mask": (E, n, 5)}``.
        """
        E, n = self.num_envs, self.n_agents
        H, W = self.grid_size
        K = self._window.size
        flat_agents, flat_shelves = self._agent_grid.reshape(-1), self._shelf_grid.reshape(-1)
        own = self._cell(self._x, self._y)  # (E, n)
        loaded = self._carry > 0
        obs = np.empty((E, n, self.obs_dim), dtype=np.float32)
        if self.normalised_coordinates:
            obs[:, :, 0] = self._x / (W - 1)
            obs[:, :, 1] = self._y / (H - 1)
        else:
            obs[:, :, 0] = self._x
            obs[:, :, 1] = self._y
        obs[:, :, 2] = loaded
        obs[:, :, 3:7] = _EYE4[self._dir]
        obs[:, :, 7] = self._highway_flat[own]
        cells = (own + self._base)[:, :, None] + self._window  # (E, n, K) flat indices
        seen_agent = flat_agents[cells].reshape(E, n * K)
        seen_shelf = flat_shelves[cells].reshape(E, n * K)
        dir_ext = np.zeros((E, n + 1), dtype=np.int64)  # id 0 (no robot) shows UP
        dir_ext[:, 1:] = self._dir
        requested = self._requested.reshape(-1)
        sensors = obs[:, :, 8:].reshape(E, n, K, 7)
        sensors[..., 0] = (seen_agent > 0).reshape(E, n, K)
        sensors[..., 1:5] = _EYE4[dir_ext.reshape(-1)[seen_agent + self._rows_agents]].reshape(E, n, K, 4)
        sensors[..., 5] = (seen_shelf > 0).reshape(E, n, K)
        sensors[..., 6] = requested[seen_shelf + self._rows_shelves].reshape(E, n, K)

        state = np.empty((E, self.state_dim), dtype=np.float32)
        state[:] = self._state_const
        per_agent = state[:, RWARE_HEADER : RWARE_HEADER + RWARE_PER_AGENT * n].reshape(E, n, RWARE_PER_AGENT)
        per_agent[:, :, 0] = self._x
        per_agent[:, :, 1] = self._y
        per_agent[:, :, 2] = loaded
        per_agent[:, :, 3:] = _EYE4[self._dir]
        cells_hw = H * W
        start = RWARE_HEADER + RWARE_PER_AGENT * n
        shelf_cells = self._shelf_grid[:, self._inner]  # (E, H*W)
        state[:, start : start + cells_hw] = shelf_cells > 0
        state[:, start + cells_hw : start + 2 * cells_hw] = requested[shelf_cells + self._rows_shelves]
        return {"obs": obs, "state": state, "action_mask": self._mask.copy()}

    def _simulate(self, actions: np.ndarray) -> np.ndarray:
        """One ``Warehouse.step`` in every world.

        :param actions: ``(E, n)`` integers in ``[0, 5)``.
        :return: ``(E, n)`` float64 rewards per robot.
        """
        E, n = actions.shape
        rows = np.arange(E)[:, None]
        x, y, d = self._x, self._y, self._dir
        loaded = self._carry > 0
        own = self._cell(x, y)
        tcell = np.where(actions == FORWARD, self._forward_cell[own, d], own)
        moving = tcell != own  # FORWARD into a wall stays, like any other action
        occupant = self._agent_grid[rows, tcell]  # (E, n) robot id at the target, 0 for none
        loaded_ext = np.zeros((E, n + 1), dtype=bool)
        loaded_ext[:, 1:] = loaded
        # A loaded robot cannot drive into a standing shelf (one not carried by the robot there).
        blocked = loaded & moving & (self._shelf_grid[rows, tcell] > 0)
        if blocked.any():
            blocked &= ~loaded_ext.reshape(-1)[occupant + self._rows_agents]
            actions = np.where(blocked, NOOP, actions)
            moving &= ~blocked
            tcell = np.where(blocked, own, tcell)
        nxt = np.where(moving, occupant - 1, np.arange(n))  # -1: an empty cell; itself: a self-loop
        committed = resolve_moves(nxt, tcell, self._cell_x, self._cell_y, own)
        go = moving & committed  # forward robots that are not committed do nothing (NOOP)

        rewards = np.zeros((E, n))
        # Moves, with the carried shelf.
        if go.any():
            e_idx, a_idx = np.nonzero(go)
            old, new = own[e_idx, a_idx], tcell[e_idx, a_idx]
            self._agent_grid[e_idx, old] = 0
            carried = self._carry[e_idx, a_idx]
            has = carried > 0
            self._shelf_grid[e_idx[has], old[has]] = 0
            self._agent_grid[e_idx, new] = a_idx + 1
            self._shelf_grid[e_idx[has], new[has]] = carried[has]
            new_x, new_y = self._cell_x[new], self._cell_y[new]
            x[e_idx, a_idx] = new_x
            y[e_idx, a_idx] = new_y
            self._shelf_x[e_idx[has], carried[has]] = new_x[has]
            self._shelf_y[e_idx[has], carried[has]] = new_y[has]
        # Turns.
        d[:] = np.where(actions == LEFT, _TURN_LEFT[d], np.where(actions == RIGHT, _TURN_RIGHT[d], d))
        # TOGGLE_LOAD: lift the shelf in the cell, or put the carried one down off the highways.
        toggle = actions == TOGGLE_LOAD
        if toggle.any():
            under = self._shelf_grid[rows, own]  # toggling robots did not move: own is their cell
            lift = toggle & ~loaded & (under > 0)
            drop = toggle & loaded & ~self._highway_flat[own]
            if self.reward_type == "TWO_STAGE":
                rewards += 0.5 * (drop & self._delivered)
            self._delivered &= ~drop
            self._carry[:] = np.where(lift, under, np.where(drop, 0, self._carry))

        # Deliveries, goal by goal (a new request can be delivered at the next goal at once).
        delivered = np.zeros(E, dtype=bool)
        for goal in self._goal_cells:
            shelf = self._shelf_grid[:, goal]  # (E,)
            hit = self._requested[np.arange(E), shelf]
            if not hit.any():
                continue
            delivered |= hit
            for e in np.flatnonzero(hit):
                self._replace_request(int(e), int(shelf[e]))
            carrier = self._agent_grid[hit, goal] - 1
            if self.reward_type == "GLOBAL":
                rewards[hit] += 1.0
            elif self.reward_type == "INDIVIDUAL":
                rewards[np.flatnonzero(hit), carrier] += 1.0
            else:
                self._delivered[np.flatnonzero(hit), carrier] = True
                rewards[np.flatnonzero(hit), carrier] += 0.5
        self._inactive = np.where(delivered, 0, self._inactive + 1)
        self._steps += 1
        return rewards

    def _replace_request(self, e: int, shelf: int) -> None:
        """Swap a delivered shelf in world ``e``'s queue for a new one, drawn as rware draws it."""
        candidates = np.flatnonzero(~self._requested[e, 1:]) + 1  # shelves not requested, in id order
        new = candidates[self._rngs[e].choice(candidates.size)]
        slot = int(np.flatnonzero(self._queue[e] == shelf)[0])
        self._queue[e, slot] = new
        self._requested[e, shelf] = False
        self._requested[e, new] = True

    def _done(self) -> np.ndarray:
        done = np.zeros(self.num_envs, dtype=bool)
        if self.max_inactivity_steps:
            done |= self._inactive >= self.max_inactivity_steps
        if self.max_steps:
            done |= self._steps >= self.max_steps
        return done

    # ------------------------------------------------------------------ VecEnv API
    def step_wait(self) -> DictStepReturn:
        """Step every world with the stored actions, auto-resetting finished ones.

        :return: observations (dict batch), rewards ``(n_envs,)`` float32, dones ``(n_envs,)`` bool,
            infos (``agent_rewards`` ``(n_agents,)`` float32 and ``TimeLimit.truncated``; finished worlds
            also get ``terminal_observation``).
        """
        agent_rewards = self._simulate(self._pending_actions()).astype(np.float32)
        dones = self._done()
        obs = self._observe()
        infos: list[dict[str, Any]] = [  # rware's only episode ends are its limits: truncations
            {"agent_rewards": agent_rewards[e], "TimeLimit.truncated": bool(dones[e])} for e in range(self.num_envs)
        ]
        obs = self._auto_reset(obs, dones, infos)
        return obs, self._team_reward(agent_rewards), dones, infos

    # ------------------------------------------------------------------ state access
    def get_state(self, env_idx: int) -> dict[str, Any]:
        """Copy out the state of one world.

        :param env_idx: world index.
        :return: robots' ``x``, ``y``, ``direction`` (Direction values), ``carrying`` (shelf id or 0),
            ``has_delivered``; ``shelf_x``, ``shelf_y`` (``(n_shelves,)``, ids 1..S in order),
            ``request_queue`` (shelf ids in rware's order), ``steps``, ``inactive_steps``.
        """
        e = env_idx
        return {
            "x": self._x[e].copy(),
            "y": self._y[e].copy(),
            "direction": self._dir[e].copy(),
            "carrying": self._carry[e].copy(),
            "has_delivered": self._delivered[e].copy(),
            "shelf_x": self._shelf_x[e, 1:].copy(),
            "shelf_y": self._shelf_y[e, 1:].copy(),
            "request_queue": self._queue[e].copy(),
            "steps": int(self._steps[e]),
            "inactive_steps": int(self._inactive[e]),
        }

    def set_state(self, env_idx: int, **state: Any) -> dict[str, np.ndarray]:
        """Overwrite the state of one world (keys of :meth:`get_state`; missing ones are kept).

        :param env_idx: world index.
        :param state: the new values.
        :return: that world's observation (dict without batch axis).
        :raises ValueError: for an unknown key, or robots or shelves sharing a cell.
        """
        if not is_int(env_idx) or not 0 <= env_idx < self.num_envs:
            raise ValueError(f"env_idx must be in [0, {self.num_envs}), got {env_idx!r}.")
        e = int(env_idx)
        known = {"x", "y", "direction", "carrying", "has_delivered", "shelf_x", "shelf_y", "request_queue", "steps",
                 "inactive_steps"}  # fmt: skip
        if set(state) - known:
            raise ValueError(f"Unknown state keys {sorted(set(state) - known)}. Fix: use the keys of get_state().")
        arrays = {"x": self._x, "y": self._y, "direction": self._dir, "carrying": self._carry,
                  "has_delivered": self._delivered, "request_queue": self._queue}  # fmt: skip
        for key, arr in arrays.items():
            if key in state:
                arr[e] = state[key]
        if "shelf_x" in state:
            self._shelf_x[e, 1:] = state["shelf_x"]
        if "shelf_y" in state:
            self._shelf_y[e, 1:] = state["shelf_y"]
        if "steps" in state:
            self._steps[e] = state["steps"]
        if "inactive_steps" in state:
            self._inactive[e] = state["inactive_steps"]
        self._requested[e] = False
        self._requested[e, self._queue[e]] = True
        carried = self._carry[e][self._carry[e] > 0]
        self._shelf_x[e, carried] = self._x[e][self._carry[e] > 0]
        self._shelf_y[e, carried] = self._y[e][self._carry[e] > 0]
        agent_cells = self._cell(self._x[e], self._y[e])
        shelf_cells = self._cell(self._shelf_x[e, 1:], self._shelf_y[e, 1:])
        if np.unique(agent_cells).size < self.n_agents or np.unique(shelf_cells).size < self.n_shelves:
            raise ValueError("Two robots (or two shelves) share a cell. Fix: give every robot and shelf its own cell.")
        self._agent_grid[e] = 0
        self._agent_grid[e, agent_cells] = np.arange(1, self.n_agents + 1)
        self._shelf_grid[e] = 0
        self._shelf_grid[e, shelf_cells] = np.arange(1, self.n_shelves + 1)
        obs = self._observe()
        return {key: value[e].copy() for key, value in obs.items()}
