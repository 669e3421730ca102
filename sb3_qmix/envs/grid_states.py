"""Global states of the grid worlds RWARE and LBF, read from the simulator for the mixer and the experts.

Neither env has a ``state()``. Their per-agent observations are what the agents act on; the
global state here is what QMIX's mixer and the grid experts (:mod:`sb3_qmix.planners.rware`,
:mod:`sb3_qmix.planners.lbf`) read. The layouts are defined once, here, and parsed by the
planners' task adapters with the ``*_layout`` helpers below.
"""

from __future__ import annotations

from typing import Any

import numpy as np

# RWARE: header, then per agent, then per grid cell (row-major, rows x cols).
RWARE_HEADER = 2  # n_rows, n_cols
RWARE_PER_AGENT = 7  # x (column), y (row), carrying, direction one-hot (up, down, left, right)
RWARE_LAYERS = ("shelf", "requested", "highway", "goal")  # shelf: standing or carried shelf in the cell


def rware_state_dim(n_agents: int, n_rows: int, n_cols: int) -> int:
    """:return: length of :func:`rware_state` for this warehouse."""
    return RWARE_HEADER + RWARE_PER_AGENT * n_agents + len(RWARE_LAYERS) * n_rows * n_cols


def rware_state(env: Any) -> np.ndarray:
    """The global state of a ``rware.warehouse.Warehouse``.

    Layout: ``[n_rows, n_cols]``; per agent in env order ``[x, y, carrying, up, down, left, right]``;
    then the layers ``shelf``, ``requested``, ``highway``, ``goal`` as ``n_rows * n_cols`` 0/1 cells
    each (row-major, cell ``(row y, column x)``). A carried shelf sits in its carrier's cell.

    :param env: the unwrapped Warehouse (after ``reset``).
    :return: the state, float32.
    """
    n_rows, n_cols = env.grid_size
    out = np.zeros(rware_state_dim(len(env.agents), n_rows, n_cols), dtype=np.float32)
    out[0], out[1] = n_rows, n_cols
    for i, agent in enumerate(env.agents):
        base = RWARE_HEADER + RWARE_PER_AGENT * i
        out[base : base + 3] = agent.x, agent.y, float(agent.carrying_shelf is not None)
        out[base + 3 + agent.dir.value] = 1.0  # Direction: UP 0, DOWN 1, LEFT 2, RIGHT 3
    layers = out[RWARE_HEADER + RWARE_PER_AGENT * len(env.agents) :].reshape(len(RWARE_LAYERS), n_rows, n_cols)
    for shelf in env.shelfs:
        layers[0, shelf.y, shelf.x] = 1.0
    for shelf in env.request_queue:
        layers[1, shelf.y, shelf.x] = 1.0
    layers[2] = env.highways
    for x, y in env.goals:  # goals are stored (x, y)
        layers[3, y, x] = 1.0
    return out


def rware_layout(state: np.ndarray, n_agents: int) -> tuple[int, int, np.ndarray, np.ndarray]:
    """Split one :func:`rware_state` vector.

    :param state: the state, shape ``(state_dim,)``.
    :param n_agents: number of agents.
    :return: ``n_rows``, ``n_cols``, agents ``(n_agents, 7)`` and layers ``(4, n_rows, n_cols)``.
    :raises ValueError: when the vector is not an RWARE state of that many agents.
    """
    state = np.asarray(state, dtype=np.float32).reshape(-1)
    if state.size < RWARE_HEADER:
        raise ValueError(f"an RWARE state has at least {RWARE_HEADER} entries, got {state.size}.")
    n_rows, n_cols = int(round(float(state[0]))), int(round(float(state[1])))
    if n_rows < 1 or n_cols < 1 or state.size != rware_state_dim(n_agents, n_rows, n_cols):
        need = rware_state_dim(n_agents, max(n_rows, 0), max(n_cols, 0))
        raise ValueError(
            f"state of length {state.size} is not an RWARE global state of {n_agents} agents "
            f"(header says a {n_rows}x{n_cols} grid, which needs {need}). "
            "Fix: build the env with make_ma_vec_env('rware:...') so the adapter exposes this state."
        )
    agents = state[RWARE_HEADER : RWARE_HEADER + RWARE_PER_AGENT * n_agents].reshape(n_agents, RWARE_PER_AGENT)
    layers = state[RWARE_HEADER + RWARE_PER_AGENT * n_agents :].reshape(len(RWARE_LAYERS), n_rows, n_cols)
    return n_rows, n_cols, agents, layers


# LBF: the full-sight observation layout with the players in env order (not self first).
LBF_HEADER = 2  # n_rows, n_cols


def lbf_state_dim(n_agents: int, max_food: int) -> int:
    """:return: length of :func:`lbf_state`."""
    return LBF_HEADER + 3 * max_food + 3 * n_agents


def lbf_state(env: Any) -> np.ndarray:
    """The global state of an ``lbforaging`` ``ForagingEnv``.

    Layout: ``[n_rows, n_cols]``, then ``(row, col, level)`` of each food still on the field
    (``(-1, -1, 0)`` for eaten ones, ``max_num_food`` slots, in row-major order as LBF's own
    observations list them), then ``(row, col, level)`` of each player in env order. With full sight
    (the default tasks) this is what every agent observes, reordered; with partial sight it is more.

    :param env: the unwrapped ForagingEnv (after ``reset``).
    :return: the state, float32.
    """
    field = np.asarray(env.field)
    out = np.zeros(lbf_state_dim(len(env.players), env.max_num_food), dtype=np.float32)
    out[0], out[1] = field.shape
    food = out[LBF_HEADER : LBF_HEADER + 3 * env.max_num_food].reshape(env.max_num_food, 3)
    food[:] = (-1, -1, 0)
    for k, (row, col) in enumerate(zip(*np.nonzero(field), strict=False)):
        if k < env.max_num_food:
            food[k] = row, col, field[row, col]
    players = out[LBF_HEADER + 3 * env.max_num_food :].reshape(len(env.players), 3)
    for i, player in enumerate(env.players):
        players[i] = player.position[0], player.position[1], player.level
    return out


def lbf_layout(state: np.ndarray, n_agents: int) -> tuple[int, int, np.ndarray, np.ndarray]:
    """Split one :func:`lbf_state` vector.

    :param state: the state, shape ``(state_dim,)``.
    :param n_agents: number of agents.
    :return: ``n_rows``, ``n_cols``, foods ``(max_food, 3)`` and players ``(n_agents, 3)`` as ``(row, col, level)``.
    :raises ValueError: when the vector is not an LBF state of that many agents.
    """
    state = np.asarray(state, dtype=np.float32).reshape(-1)
    rest = state.size - LBF_HEADER - 3 * n_agents
    if state.size < LBF_HEADER or rest < 0 or rest % 3:
        raise ValueError(
            f"state of length {state.size} is not an LBF global state of {n_agents} agents. "
            "Fix: build the env with make_ma_vec_env('lbforaging:...') so the adapter exposes this state."
        )
    n_rows, n_cols = int(round(float(state[0]))), int(round(float(state[1])))
    foods = state[LBF_HEADER : LBF_HEADER + rest].reshape(-1, 3)
    players = state[LBF_HEADER + rest :].reshape(n_agents, 3)
    return n_rows, n_cols, foods, players
