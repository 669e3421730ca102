"""RWARE's collision rule, batched: which robots that drive forward get to move.

rware 2.0 (``Warehouse.step``) builds a networkx ``DiGraph`` with one edge per robot, from its
cell to the cell it wants (a self-loop for a robot that stays, or a loaded robot facing a
standing shelf), and resolves each weakly connected component on its own:

- a cycle longer than 2 (a self-loop counts, length 1) moves the robots on it, nothing else;
- a 2-cycle (two robots swapping cells) moves nobody in the component;
- otherwise (a tree of robots queueing towards one empty cell) ``nx.dag_longest_path`` moves
  one longest queue.

Every robot leaves one edge, so a component holds at most one cycle and a tree has exactly one
sink (the empty cell). :func:`resolve_moves` computes the same outcome with array operations
over ``(n_envs, n_agents)``. The only free choice is which of several equally long queues wins:
networkx takes the first predecessor in the order the component's copy lists its nodes, which is
the graph's node insertion order, or, for a component with less than half of the graph's nodes,
the iteration order of a Python ``set`` of ``(x, y)`` tuples (``FilterAtlas.__iter__``).
The first case is reproduced with array ranks; worlds with a tie in the second case are resolved
by :func:`nx_committed`, which replays networkx's own set constructions in pure Python (same
insertions, so the same hash-table order) for that world.

This mirrors networkx 3.x (read from 3.6.1: ``_plain_bfs`` returning its ``seen`` set,
``show_nodes``, ``FilterAtlas.__iter__``, ``Graph.copy``, ``dag_longest_path``); another networkx
whose iteration orders differ would break ties differently, which ``tests/test_vec_rware.py``
detects by comparing with the installed networkx.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = ["nx_committed", "resolve_moves"]

Cell = tuple[int, int]


def nx_committed(starts: Sequence[Cell], targets: Sequence[Cell]) -> list[bool]:
    """Which robots rware's networkx rule lets stay committed, for one world (pure Python).

    Mirrors networkx 3.x step by step: ``weakly_connected_components`` (``_plain_bfs``), then per
    component ``G.subgraph(c).copy()`` (whose node order is insertion order, or the order of a
    ``set`` built from ``c`` when the component has less than half of the nodes), ``find_cycle``
    and ``dag_longest_path`` (first best predecessor wins).

    :param starts: each robot's cell ``(x, y)``, in agent order.
    :param targets: the cell each robot's edge points to (its own cell when it stays).
    :return: per robot, whether it is committed (a robot that is not must not move).
    """
    succ: dict[Cell, dict[Cell, None]] = {}
    pred: dict[Cell, dict[Cell, None]] = {}
    for s, t in zip(starts, targets, strict=True):
        for node in (s, t):
            if node not in succ:
                succ[node], pred[node] = {}, {}
        succ[s][t] = None
        pred[t][s] = None
    agent_at = {s: i for i, s in enumerate(starts)}
    committed = [False] * len(starts)
    n_nodes = len(succ)
    seen: set[Cell] = set()
    for source in succ:
        if source in seen:
            continue
        comp = _plain_bfs(succ, pred, n_nodes - len(seen), source)
        seen.update(comp)
        cycle = _cycle(succ, comp)
        if cycle is not None:
            if len(cycle) != 2:
                for node in cycle:
                    committed[agent_at[node]] = True
            continue
        for node in _longest_path(succ, comp, n_nodes):
            if node in agent_at:
                committed[agent_at[node]] = True
    return committed


def _plain_bfs(succ: dict, pred: dict, n: int, source: Cell) -> set[Cell]:
    # networkx.algorithms.components.weakly_connected._plain_bfs: the set is built in this order.
    seen = {source}
    nextlevel = [source]
    while nextlevel:
        thislevel, nextlevel = nextlevel, []
        for v in thislevel:
            for w in succ[v]:
                if w not in seen:
                    seen.add(w)
                    nextlevel.append(w)
            for w in pred[v]:
                if w not in seen:
                    seen.add(w)
                    nextlevel.append(w)
            if len(seen) == n:
                return seen
    return seen


def _cycle(succ: dict, comp: set[Cell]) -> list[Cell] | None:
    # Out-degree <= 1: walking successors from any node ends in the component's only cycle, if any.
    node = next(iter(comp))
    path: dict[Cell, int] = {}
    while node not in path:
        path[node] = len(path)
        nxt = next(iter(succ[node]), None)
        if nxt is None:
            return None
        node = nxt
    return list(path)[path[node] :]


def _longest_path(succ: dict, comp: set[Cell], n_nodes: int) -> list[Cell]:
    # G.subgraph(comp): show_nodes(nbunch_iter(comp)) stores set(<generator over comp>).
    shown = set(x for x in comp)  # noqa: C401  (a generator, as networkx builds it: same insertion order)
    # FilterAtlas.__iter__ walks the set when it is under half of the graph, else the graph's nodes.
    order = list(shown) if 2 * len(shown) < n_nodes else [x for x in succ if x in shown]
    # .copy() adds edges by walking nodes in that order: that is each node's predecessor order.
    preds: dict[Cell, list[Cell]] = {v: [] for v in order}
    for u in order:
        for v in succ[u]:
            preds[v].append(u)
    dist: dict[Cell, tuple[int, Cell]] = {}

    def length(v: Cell) -> int:
        if v not in dist:
            best: tuple[int, Cell] = (0, v)
            for i, u in enumerate(preds[v]):
                d = length(u) + 1
                if i == 0 or d > best[0]:  # max() keeps the first of equals
                    best = (d, u)
            dist[v] = best
        return dist[v][0]

    sink = next(v for v in order if not succ[v])
    length(sink)
    path = [sink]
    v = sink
    while dist[v][1] != v:
        v = dist[v][1]
        path.append(v)
    return path


def resolve_moves(
    nxt: np.ndarray, target_cell: np.ndarray, cell_x: np.ndarray, cell_y: np.ndarray, own_cell: np.ndarray
) -> np.ndarray:
    """RWARE's collision rule for a batch of worlds.

    :param nxt: ``(E, n)`` for each robot, the robot whose cell it wants (itself when it stays),
        or ``-1`` when it drives into an empty cell.
    :param target_cell: ``(E, n)`` the wanted cell's number (its own cell when it stays).
    :param cell_x: ``(n_cells,)`` column ``x`` of each cell number (for the pure-Python fallback).
    :param cell_y: ``(n_cells,)`` row ``y`` of each cell number.
    :param own_cell: ``(E, n)`` each robot's cell number.
    :return: ``(E, n)`` bool, whether each robot is committed; a moving robot that is not stays.
    """
    E, n = nxt.shape
    ar = np.arange(n)
    rows = np.arange(E)[:, None]
    # Walk n steps along the edges: robots that come back to themselves are on a cycle.
    cyc_len = np.zeros((E, n), dtype=np.int64)
    p = nxt
    for k in range(1, n + 1):
        cyc_len[(p == ar) & (cyc_len == 0)] = k
        p = np.where(p >= 0, nxt[rows, np.maximum(p, 0)], -1)
    on_cycle = cyc_len > 0
    tree = p < 0  # the walk ended in an empty cell, so the component is a tree
    committed = on_cycle & (cyc_len != 2)
    if not tree.any():
        return committed

    # Trees. pred[e, i, j]: robot j drives into robot i's cell.
    pred = (nxt[:, None, :] == ar[:, None]) & tree[:, None, :] & (ar[:, None] != ar)
    # dist: networkx's longest-path length ending at the robot's cell (robots queued behind it).
    dist = np.zeros((E, n), dtype=np.int64)
    if n > 1:
        for _ in range(n - 1):
            dist = np.where(pred, dist[:, None, :] + 1, 0).max(axis=2)
    # Node insertion rank of a robot's cell: 2i for robot i's own edge, 2j + 1 if robot j < i
    # named it as its target first.
    rank = np.where(pred, 2 * ar + 1, 2 * n).min(axis=2)
    rank = np.minimum(rank, 2 * ar)
    # Siblings: tree robots that want the same cell.
    sib = (target_cell[:, :, None] == target_cell[:, None, :]) & tree[:, :, None] & tree[:, None, :]
    sib &= ar[:, None] != ar
    d_i, d_j = dist[:, :, None], dist[:, None, :]
    beats = (d_i > d_j) | ((d_i == d_j) & (rank[:, :, None] < rank[:, None, :]))
    wins = tree & ~(sib & ~beats).any(axis=2)
    # Committed when it wins at every cell on its way to the empty cell.
    chain = wins.copy()
    for _ in range(n - 1):
        chain = wins & np.where(nxt >= 0, chain[rows, np.maximum(nxt, 0)], True)
    committed |= chain

    # Ties inside components with less than half of the graph's nodes follow a set's order.
    tie = (sib & (d_i == d_j)).any(axis=2)
    if tie.any():
        last = np.where(nxt >= 0, nxt, ar)
        for _ in range(n - 1):
            last = np.where(nxt[rows, last] >= 0, nxt[rows, last], last)
        root = np.where(tree, target_cell[rows, last], -1)  # the component's empty cell
        same_root = (root[:, :, None] == root[:, None, :]) & tree[:, :, None]
        comp_nodes = same_root.sum(axis=2) + 1
        first_root = tree & ~(same_root & (ar[None, :] < ar[:, None])[None]).any(axis=2)
        n_nodes = n + first_root.sum(axis=1)
        shorter = 2 * comp_nodes < n_nodes[:, None]
        for e in np.flatnonzero((tie & shorter).any(axis=1)):
            s = [(int(cell_x[c]), int(cell_y[c])) for c in own_cell[e]]
            t = [(int(cell_x[c]), int(cell_y[c])) for c in target_cell[e]]
            committed[e] = nx_committed(s, t)
    return committed
