"""A batched numpy re-implementation of level-based foraging (``lbforaging`` 2.0 ``ForagingEnv``) as an SB3 ``VecEnv``.

Steps ``n_envs`` foraging fields at once and exposes exactly the spaces, observations, rewards,
infos and episode ends of ``make_ma_vec_env("lbforaging:<id>", vectorized=False)``
(``DummyVecEnv`` of :class:`~sb3_qmix.envs.ParallelEnvAdapter` over
:class:`~sb3_qmix.envs.gymma.GymmaParallelEnv`), without lbforaging's per-player Python objects,
its namedtuple observations and its per-step list of valid actions.

Spawning (player levels and cells, food levels and cells with their spacing rule and
``force_coop``), action validity, the collision rule, loading, the normalised rewards and the
penalty, the sight-limited vector observation and the episode limit follow
``lbforaging/foraging/environment.py`` line by line, quirks included (see :class:`VecLbf`).
Variants it does not cover (grid observations, rendering, non-square fields) are refused by
:func:`lbf_port_problem`.
"""

from __future__ import annotations

import numbers
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np
from gymnasium import spaces

from sb3_qmix.envs.batched_vec_env import BatchedVecEnv, DictObs, DictStepReturn, is_int, registered_spec
from sb3_qmix.envs.entities import find_entity_layout
from sb3_qmix.envs.grid_states import LBF_HEADER, lbf_state_dim

__all__ = ["VecLbf", "lbf_port_kwargs", "lbf_port_problem"]

NONE, NORTH, SOUTH, WEST, EAST, LOAD = range(6)
_N_ACTIONS = 6
_D_ROW = np.array([0, -1, 1, 0, 0, 0])
_D_COL = np.array([0, 0, 0, -1, 1, 0])
_SPAWN_ATTEMPTS = 1000  # lbforaging's bound on rejection-sampling attempts

# ForagingEnv.__init__ arguments; the first ones have no default there.
_REQUIRED = ("players", "min_player_level", "max_player_level", "min_food_level", "max_food_level", "field_size",
             "max_num_food", "sight", "max_episode_steps", "force_coop")  # fmt: skip
_DEFAULTS: dict[str, Any] = {
    "normalize_reward": True,
    "grid_observation": False,
    "observe_agent_levels": True,
    "penalty": 0.0,
    "render_mode": None,
}
# gymnasium.make options: the passive checker is off either way; a TimeLimit is covered (``time_limit``).
_MAKE_OPTIONS = ("disable_env_checker", "time_limit")


def _is_real(value: Any) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


def _levels(value: Any, count: int, name: str, none_ok: bool = False) -> tuple[np.ndarray | None, str | None]:
    """A scalar or per-item level setting as lbforaging reads it: ``(array of count ints, None)`` or ``(None, why not)``."""
    if value is None:
        return None, None if none_ok else f"{name}=None is not a level"
    items = list(value) if isinstance(value, Iterable) and not isinstance(value, str) else [value] * count
    if len(items) != count:
        return None, f"{name} has {len(items)} entries, lbforaging asserts {count}"
    if not all(is_int(v) and v >= 0 for v in items):
        return None, f"{name}={value!r} must hold non-negative integers"
    return np.array(items, dtype=np.int64), None


def lbf_port_problem(kwargs: Mapping[str, Any]) -> str | None:
    """Why :class:`VecLbf` cannot reproduce a ``ForagingEnv`` built with these arguments.

    :param kwargs: ``ForagingEnv`` keyword arguments (a registered id's kwargs merged with the
        user's), plus ``time_limit`` for a ``gymnasium.make(max_episode_steps=...)`` wrapper.
    :return: ``None`` when the port covers them, else a sentence naming the argument.
    """
    unknown = sorted(set(kwargs) - set(_REQUIRED) - set(_DEFAULTS) - set(_MAKE_OPTIONS))
    if unknown:
        return f"the arguments {unknown} are not covered by VecLbf"
    missing = [name for name in _REQUIRED if name not in kwargs]
    if missing:
        return f"the ForagingEnv arguments {missing} are missing"
    kw = {**_DEFAULTS, **kwargs}
    if kw["render_mode"] is not None:
        return "VecLbf does not render (render_mode must be None)"
    if kw["grid_observation"]:
        return "grid_observation=True (the 3-layer grid observation) is not covered"
    n, F = kw["players"], kw["max_num_food"]
    if not is_int(n) or n < 1:
        return f"players={n!r} must be a positive integer"
    if not is_int(F) or F < 0:
        return f"max_num_food={F!r} must be a non-negative integer"
    try:
        rows, cols = (int(v) for v in kw["field_size"])
    except (TypeError, ValueError):
        return f"field_size={kw['field_size']!r} must be (rows, cols)"
    if rows != cols:
        return (
            f"field_size={kw['field_size']!r}: non-square fields are not covered "
            "(lbforaging's observation bounds swap rows and columns)"
        )
    if rows < 3:
        return f"field_size={kw['field_size']!r}: lbforaging spawns food inside the border, which needs at least 3 rows"
    lo, why = _levels(kw["min_player_level"], n, "min_player_level")
    hi, why2 = _levels(kw["max_player_level"], n, "max_player_level")
    if why or why2:
        return why or why2
    assert lo is not None and hi is not None
    if (lo > hi).any():
        return "min_player_level exceeds max_player_level for some player (lbforaging asserts it)"
    flo, why = _levels(kw["min_food_level"], F, "min_food_level")
    fhi, why2 = _levels(kw["max_food_level"], F, "max_food_level", none_ok=True)
    if why or why2:
        return why or why2
    if fhi is not None and flo is not None and (flo > fhi).any():
        return "min_food_level exceeds max_food_level for some food (lbforaging asserts it)"
    if not is_int(kw["sight"]) or kw["sight"] < 0:
        return f"sight={kw['sight']!r} must be a non-negative integer"
    if not is_int(kw["max_episode_steps"]) or kw["max_episode_steps"] < 1:
        return f"max_episode_steps={kw['max_episode_steps']!r} must be a positive integer"
    limit = kw.get("time_limit")
    if limit is not None and (not is_int(limit) or limit < 1):
        return f"the gymnasium.make time limit max_episode_steps={limit!r} must be a positive integer"
    if not _is_real(kw["penalty"]):
        return f"penalty={kw['penalty']!r} must be a number"
    for name in ("force_coop", "normalize_reward", "observe_agent_levels"):
        if not isinstance(kw[name], (bool, np.bool_, int)):
            return f"{name}={kw[name]!r} must be a bool"
    return None


def lbf_port_kwargs(gym_id: str, env_kwargs: Mapping[str, Any] | None = None) -> dict[str, Any] | None:
    """The ``ForagingEnv`` arguments of a registered lbforaging id with the user's overrides.

    ``env_kwargs`` go to ``gymnasium.make``, which takes ``max_episode_steps`` itself (a
    ``TimeLimit`` wrapper on top of the env's own 50-step limit): it comes back as ``time_limit``.

    :param gym_id: e.g. ``"Foraging-8x8-2p-2f-coop-v3"`` or ``"lbforaging:Foraging-8x8-2p-2f-coop-v3"``.
    :param env_kwargs: the user's keyword arguments (as given to ``gymnasium.make``).
    :return: the merged arguments, or ``None`` when the id is not an lbforaging ``ForagingEnv``.
    """
    spec = registered_spec(gym_id, "lbforaging", "lbforaging.foraging:ForagingEnv")
    if spec is None:
        return None
    user = dict(env_kwargs or {})
    limit = user.pop("max_episode_steps", None)
    if limit is None:
        limit = spec.max_episode_steps
    merged = {**dict(spec.kwargs), **user}
    if limit is not None:
        merged["time_limit"] = limit
    return merged


def _compact(values: np.ndarray, visible: np.ndarray, fill: np.ndarray) -> np.ndarray:
    """Move the visible items to the front, keeping their order; the rest become ``fill``.

    :param values: ``(..., K, D)``.
    :param visible: ``(..., K)`` bool.
    :param fill: ``(D,)``.
    :return: ``(..., K, D)``.
    """
    if visible.all():
        return values
    order = np.argsort(~visible, axis=-1, kind="stable")
    moved = np.take_along_axis(values, order[..., None], axis=-2)
    keep = np.take_along_axis(visible, order, axis=-1)
    return np.where(keep[..., None], moved, fill)


class VecLbf(BatchedVecEnv):
    """``n_envs`` level-based foraging fields (lbforaging 2.0, vector observations) stepped as one numpy batch.

    Spaces (identical to ``ParallelEnvAdapter`` around ``GymmaParallelEnv(gymnasium.make(id))``),
    with ``F = max_num_food``, ``n = players`` and ``obs_dim = 3 F + 3 n`` (``3 F + 2 n`` without
    ``observe_agent_levels``):

    - observation: ``Dict(obs=Box((n, obs_dim)), state=Box((state_dim,)), action_mask=MultiBinary((n, 6)))``;
      ``obs[i]`` is lbforaging's observation of player ``i``: ``(row, col, level)`` of the food in
      its sight window (row-major, padded with ``(-1, -1, 0)``), then ``(row, col, level)`` of the
      players it sees, itself first, the others in env order (padded likewise); coordinates are
      relative to the window's top-left cell, clipped to the field. ``state`` is
      :func:`~sb3_qmix.envs.grid_states.lbf_state`. The mask is all ones, and only ``NONE`` in
      the terminal observation of a finished task, as the adapter gives it.
    - action: ``MultiDiscrete([6] * n)`` (NONE, NORTH, SOUTH, WEST, EAST, LOAD); an invalid
      action (into the border or a food cell, LOAD without adjacent food) is NONE.
    - reward: the ``"sum"`` (or ``"mean"``) of the players' rewards, which are in
      ``info["agent_rewards"]`` (``(n,)`` float32). A food item is collected when the loading
      players next to it have levels adding up to at least its level; each of them gets
      ``level * food / (sum of their levels * total food spawned)`` (normalised) or
      ``level * food``; a failed load costs each of them ``penalty``.

    Episodes end when all food is collected (a termination) or after ``max_episode_steps`` steps
    (or a ``gymnasium.make`` ``time_limit``, whichever comes first; a truncation), as
    ``GymmaParallelEnv`` reports them: ``info["TimeLimit.truncated"]`` and
    ``info["terminal_observation"]``, then the field is reset automatically.

    lbforaging's rules, kept as they are: players do not block moves, only food cells and the
    border do; players whose targets coincide (staying counts as targeting one's own cell) all
    stay, every other player moves, so two players can swap cells, and a player can end up in the
    cell of one whose move failed; a player sees the others whose offset from its clipped window
    lies in ``[0, 2 sight]``, which near the top or left border includes players beyond the window
    (food is only seen inside it). Food never spawns on the border nor next to other food (3x3
    block and 2 cells along row and column), so each player is next to at most one item and the
    order in which lbforaging resolves loads does not matter.

    Seeding: every field owns a ``numpy.random.Generator`` (``gymnasium.utils.seeding.np_random``)
    and makes lbforaging's draws with the same calls in the same order (level permutations,
    rejection-sampled cells, levels), so field ``i`` seeded with ``s + i`` replays
    ``reset(seed=s + i)`` of the gymma env and the unseeded resets after it.

    :param n_envs: number of fields.
    :param players: players per field.
    :param min_player_level: lowest player level (scalar or one per player).
    :param max_player_level: highest player level (scalar or one per player).
    :param min_food_level: lowest food level (scalar or one per food).
    :param max_food_level: highest food level (scalar, one per food, or ``None``: the sum of the
        three lowest player levels).
    :param field_size: ``(rows, cols)``, square.
    :param max_num_food: food items spawned.
    :param sight: cells seen in each direction.
    :param max_episode_steps: the env's own episode limit.
    :param force_coop: every food at its highest level.
    :param normalize_reward: divide rewards as lbforaging does (a whole field's food adds up to 1).
    :param grid_observation: must be ``False``.
    :param observe_agent_levels: include player levels in the observations.
    :param penalty: cost of a failed load to each loading player.
    :param render_mode: must be ``None``.
    :param time_limit: a ``gymnasium.make(max_episode_steps=...)`` wrapper's limit (``None``: none).
    :param reward_aggregation: ``"sum"`` or ``"mean"`` of the players' rewards.
    :param seed: seed of field 0 (field ``i`` gets ``seed + i``); ``None`` for random seeds.
    :param gym_id: the registered id, kept in ``metadata["gym_id"]``.
    :param disable_env_checker: accepted and unused (a ``gymnasium.make`` option).
    :param kwargs: anything else is refused with the reason (lbforaging has no such argument).
    :raises ValueError: for a variant the port does not cover (use ``vectorized=False``).
    """

    actions_fix = "pass 0 (none), 1 (north), 2 (south), 3 (west), 4 (east) or 5 (load)."
    render_fix = (
        "build the original env to look at episodes, e.g. "
        "make_ma_vec_env('lbforaging:Foraging-8x8-2p-2f-coop-v3', vectorized=False, "
        "env_kwargs=dict(render_mode='rgb_array'))."
    )
    worlds_name = "fields"

    def __init__(
        self,
        n_envs: int = 8,
        players: int = 2,
        min_player_level: int | Sequence[int] = 1,
        max_player_level: int | Sequence[int] = 2,
        min_food_level: int | Sequence[int] = 1,
        max_food_level: int | Sequence[int] | None = None,
        field_size: tuple[int, int] = (8, 8),
        max_num_food: int = 2,
        sight: int = 8,
        max_episode_steps: int = 50,
        force_coop: bool = True,
        normalize_reward: bool = True,
        grid_observation: bool = False,
        observe_agent_levels: bool = True,
        penalty: float = 0.0,
        render_mode: str | None = None,
        time_limit: int | None = None,
        reward_aggregation: str = "sum",
        seed: int | None = None,
        gym_id: str | None = None,
        disable_env_checker: bool | None = None,
        **kwargs: Any,
    ) -> None:
        self._check_args(n_envs, reward_aggregation, seed)
        given = dict(
            players=players, min_player_level=min_player_level, max_player_level=max_player_level,
            min_food_level=min_food_level, max_food_level=max_food_level, field_size=field_size,
            max_num_food=max_num_food, sight=sight, max_episode_steps=max_episode_steps, force_coop=force_coop,
            normalize_reward=normalize_reward, grid_observation=grid_observation,
            observe_agent_levels=observe_agent_levels, penalty=penalty, render_mode=render_mode, time_limit=time_limit,
            **kwargs,
        )  # fmt: skip
        problem = lbf_port_problem(given)
        if problem is not None:
            raise ValueError(
                f"VecLbf cannot reproduce this LBF variant: {problem}. "
                "Fix: build the original env with make_ma_vec_env('lbforaging:<id>', vectorized=False)."
            )
        n, F = int(players), int(max_num_food)
        R, C = (int(v) for v in field_size)
        self.n_agents, self.n_food = n, F
        self.n_actions = _N_ACTIONS
        self.field_size = (R, C)
        self.sight = int(sight)
        self._full_sight = self.sight >= max(R, C) - 1  # (the registered ids without -2s)
        self.max_episode_steps = int(max_episode_steps)
        self.time_limit = int(time_limit) if time_limit is not None else None
        # what the adapter reads: the shortest declared limit
        self.max_episode_length = min(self.max_episode_steps, self.time_limit or self.max_episode_steps)
        self.force_coop = bool(force_coop)
        self.normalize_reward = bool(normalize_reward)
        self.observe_agent_levels = bool(observe_agent_levels)
        self.penalty = float(penalty)
        self.reward_aggregation = reward_aggregation
        self.possible_agents = [f"agent_{i}" for i in range(n)]
        self._store_levels(min_player_level, max_player_level, min_food_level, max_food_level)

        self._per_player = 3 if self.observe_agent_levels else 2
        self.obs_dim = 3 * F + self._per_player * n
        self.state_dim = lbf_state_dim(n, F)
        observation_space = self._agents_observation_space(self.obs_dim, self.state_dim)
        super().__init__(int(n_envs), observation_space, spaces.MultiDiscrete([_N_ACTIONS] * n), seed)
        metadata: dict[str, Any] = {**self.metadata, "render_fps": 5, "name": "lbforaging", "gym_id": gym_id}
        self.metadata = metadata
        self.entity_layout = find_entity_layout(self, self.obs_dim, n)  # what ParallelEnvAdapter finds
        self._allocate_field_state()

    # ------------------------------------------------------------------ construction
    def _store_levels(self, min_player_level: Any, max_player_level: Any, min_food_level: Any, max_food_level: Any) -> None:
        """Store the level bounds as arrays, one entry per player or food (``lbf_port_problem`` checked them)."""
        n, F = self.n_agents, self.n_food
        settings = ((min_player_level, n), (max_player_level, n), (min_food_level, F))
        lo, hi, food_lo = (_levels(value, count, "")[0] for value, count in settings)
        assert lo is not None and hi is not None and food_lo is not None  # (checked by lbf_port_problem)
        self._min_player_level, self._max_player_level, self._min_food_level = lo, hi, food_lo
        self._max_food_level = _levels(max_food_level, F, "", none_ok=True)[0]

    def _allocate_field_state(self) -> None:
        """Allocate the players', food's and episodes' state arrays of every field, and the observation tables."""
        E, n, F = self.num_envs, self.n_agents, self.n_food
        R, C = self.field_size
        # Players (row, col, level), in env order.
        self._row = np.zeros((E, n), dtype=np.int64)
        self._col = np.zeros((E, n), dtype=np.int64)
        self._level = np.zeros((E, n), dtype=np.int64)
        # Food slots sorted by cell (row-major, the order lbforaging lists them in); level 0: eaten or never spawned.
        self._food_row = np.zeros((E, F), dtype=np.int64)
        self._food_col = np.zeros((E, F), dtype=np.int64)
        self._food_level = np.zeros((E, F), dtype=np.int64)
        # The field padded by one cell of zeros, flat: food level per cell, and the food slot there (-1: none).
        self._Cp = C + 2
        self._cells = (R + 2) * self._Cp
        self._field = np.zeros((E, self._cells), dtype=np.int64)
        self._slot = np.full((E, self._cells), -1, dtype=np.int64)
        self._spawned = np.zeros(E, dtype=np.int64)  # ForagingEnv._food_spawned
        self._steps = np.zeros(E, dtype=np.int64)
        self._rows = np.arange(E)[:, None]
        # Player order of each observation: itself, then the others in env order.
        self._view_order = np.array([[i] + [j for j in range(n) if j != i] for i in range(n)], dtype=np.int64)
        self._pad3 = np.array([-1, -1, 0], dtype=np.int64)
        self._state_head = np.array([R, C], dtype=np.float32)

    # ------------------------------------------------------------------ simulation
    def _pcell(self, row: np.ndarray, col: np.ndarray) -> np.ndarray:
        """Flat index into the padded field."""
        return (row + 1) * self._Cp + col + 1

    def _reset_worlds(self, env_indices: Sequence[int] | np.ndarray) -> None:
        """New episodes in some fields, drawing as ``ForagingEnv.reset`` does after the gymma wrapper cleared the positions.

        :param env_indices: fields to reset.
        """
        R, C = self.field_size
        n, F = self.n_agents, self.n_food
        for e in env_indices:
            rng = self._rngs[e]
            # spawn_players: permuted level bounds, then per player a free cell and a level.
            perm = rng.permutation(n)
            lo, hi = self._min_player_level[perm], self._max_player_level[perm]
            taken: list[tuple[int, int]] = []
            levels = []
            for i in range(n):
                for _ in range(_SPAWN_ATTEMPTS):
                    row, col = int(rng.integers(0, R)), int(rng.integers(0, C))
                    if (row, col) not in taken:
                        taken.append((row, col))
                        levels.append(int(rng.integers(lo[i], hi[i] + 1)))
                        break
                else:
                    raise RuntimeError(
                        f"lbforaging found no free cell for player {i} in {_SPAWN_ATTEMPTS} attempts "
                        "(its reset would fail too). Fix: use a larger field or fewer players."
                    )
            # spawn_food: permuted level bounds, then rejection-sampled cells away from other food and players.
            if self._max_food_level is not None:
                top = self._max_food_level
            else:
                top = np.full(F, sum(sorted(levels)[:3]), dtype=np.int64)
            low = top if self.force_coop else self._min_food_level
            fperm = rng.permutation(F)
            low, top = low[fperm], top[fperm]
            foods: list[tuple[int, int, int]] = []
            attempts = 0
            while len(foods) < F and attempts < _SPAWN_ATTEMPTS:
                attempts += 1
                row, col = int(rng.integers(1, R - 1)), int(rng.integers(1, C - 1))
                if (
                    any(
                        (abs(fr - row) <= 1 and abs(fc - col) <= 1)  # neighborhood(row, col): the 3x3 block
                        or (fc == col and abs(fr - row) <= 2)  # neighborhood(..., distance=2, ignore_diag=True)
                        or (fr == row and abs(fc - col) <= 2)
                        for fr, fc, _ in foods
                    )
                    or (row, col) in taken
                ):
                    continue
                k = len(foods)
                level = int(low[k]) if low[k] == top[k] else int(rng.integers(low[k], top[k] + 1))
                foods.append((row, col, level))
            self._row[e] = [p[0] for p in taken]
            self._col[e] = [p[1] for p in taken]
            self._level[e] = levels
            self._put_food(e, foods)
            self._steps[e] = 0

    def _put_food(self, e: int, foods: list[tuple[int, int, int]]) -> None:
        """Lay out field ``e``'s food ``(row, col, level)`` (any order) in its sorted slots and padded grid."""
        foods = sorted((f for f in foods if f[2] > 0), key=lambda f: (f[0], f[1]))
        count = len(foods)
        self._food_row[e], self._food_col[e], self._food_level[e] = -1, -1, 0
        self._field[e] = 0
        self._slot[e] = -1
        if count:
            rows, cols, levels = (np.array(v, dtype=np.int64) for v in zip(*foods, strict=True))
            self._food_row[e, :count], self._food_col[e, :count], self._food_level[e, :count] = rows, cols, levels
            cells = self._pcell(rows, cols)
            self._field[e, cells] = levels
            self._slot[e, cells] = np.arange(count)
        self._spawned[e] = int(self._food_level[e].sum())

    def _observe(self) -> DictObs:
        """The observation batch of the current state.

        :return: ``{"obs": (E, n, obs_dim), "state": (E, state_dim), "action_mask": (E, n, 6)}``.
        """
        E, n, F = self.num_envs, self.n_agents, self.n_food
        R, C = self.field_size
        s = self.sight
        row, col, level = self._row, self._col, self._level
        alive = self._food_level > 0
        foods = np.stack([self._food_row, self._food_col, self._food_level], axis=-1)  # (E, F, 3)
        players = np.stack([row, col, level], axis=-1)  # (E, n, 3)
        state = np.empty((E, self.state_dim), dtype=np.float32)
        state[:, :LBF_HEADER] = self._state_head
        state[:, LBF_HEADER : LBF_HEADER + 3 * F] = _compact(foods, alive, self._pad3).reshape(E, 3 * F)
        state[:, LBF_HEADER + 3 * F :] = players.reshape(E, 3 * n)
        obs = np.empty((E, n, self.obs_dim), dtype=np.float32)
        mask = np.ones((E, n, _N_ACTIONS), dtype=np.int8)
        width = self._per_player
        if self._full_sight:  # every window is the whole field: absolute cells, everything seen
            obs[:, :, : 3 * F] = state[:, None, LBF_HEADER : LBF_HEADER + 3 * F]
            obs[:, :, 3 * F :] = players[:, self._view_order, :width].reshape(E, n, width * n)
            return {"obs": obs, "state": state, "action_mask": mask}

        # Each player's window: rows [top, bottom), cols [left, right), clipped to the field.
        top, left = np.maximum(row - s, 0), np.maximum(col - s, 0)  # (E, n)
        bottom, right = np.minimum(row + s + 1, R), np.minimum(col + s + 1, C)
        fr, fc = self._food_row[:, None, :], self._food_col[:, None, :]  # (E, 1, F)
        seen_food = alive[:, None, :] & (fr >= top[..., None]) & (fr < bottom[..., None])
        seen_food &= (fc >= left[..., None]) & (fc < right[..., None])  # (E, n, F)
        food_view = np.empty((E, n, F, 3), dtype=np.int64)
        food_view[..., 0] = fr - top[..., None]
        food_view[..., 1] = fc - left[..., None]
        food_view[..., 2] = self._food_level[:, None, :]
        food_view = _compact(food_view, seen_food, self._pad3)
        # Players relative to the window's top-left, self first; seen when the offset is in [0, 2 sight].
        order = self._view_order
        pr, pc = row[:, order] - top[..., None], col[:, order] - left[..., None]  # (E, n, n)
        seen = (pr >= 0) & (pr <= 2 * s) & (pc >= 0) & (pc <= 2 * s)
        player_view = np.empty((E, n, n, width), dtype=np.int64)
        player_view[..., 0], player_view[..., 1] = pr, pc
        if width == 3:
            player_view[..., 2] = level[:, order]
        player_view = _compact(player_view, seen, self._pad3[:width])
        obs[:, :, : 3 * F] = food_view.reshape(E, n, 3 * F)
        obs[:, :, 3 * F :] = player_view.reshape(E, n, width * n)
        return {"obs": obs, "state": state, "action_mask": mask}

    def _simulate(self, actions: np.ndarray) -> np.ndarray:
        """One ``ForagingEnv.step`` in every field.

        :param actions: ``(E, n)`` integers in ``[0, 6)``.
        :return: ``(E, n)`` float64 rewards per player.
        """
        E, n = actions.shape
        R, C = self.field_size
        rows = self._rows
        row, col = self._row, self._col
        own = self._pcell(row, col)
        # Valid actions (ForagingEnv._is_valid_action, on the state before the step); others are NONE.
        t_row, t_col = row + _D_ROW[actions], col + _D_COL[actions]
        inside = (t_row >= 0) & (t_row < R) & (t_col >= 0) & (t_col < C)
        target = self._pcell(t_row, t_col)  # the padding absorbs one cell beyond the border
        field = self._field
        moving = (actions >= NORTH) & (actions <= EAST)
        ok_move = moving & inside & (field[rows, target] == 0)
        loading = actions == LOAD
        if loading.any():
            cp = self._Cp
            adjacent = field[rows, own - cp] + field[rows, own + cp] + field[rows, own - 1] + field[rows, own + 1]
            loading &= adjacent > 0
        # Moves: a cell targeted by exactly one player (its own cell when it stays) takes it.
        target = np.where(ok_move, target, own)
        alone = (target[:, :, None] == target[:, None, :]).sum(axis=2) == 1
        go = ok_move & alone
        if go.any():
            row[:] = np.where(go, t_row, row)
            col[:] = np.where(go, t_col, col)

        rewards = np.zeros((E, n))
        if loading.any():
            # Loaders stay where they are; each is next to exactly one food (the spawn's spacing rule).
            # adjacent_food_location looks north (row > 1), south, west (col > 1), east, in that order.
            cp = self._Cp
            north, south, west, east = own - cp, own + cp, own - 1, own + 1
            food_cell = np.where(
                (row > 1) & (field[rows, north] > 0), north,
                np.where((row < R - 1) & (field[rows, south] > 0), south,
                         np.where((col > 1) & (field[rows, west] > 0), west, east)),
            )  # fmt: skip
            food_cell = np.where(loading, food_cell, -1 - np.arange(n))  # distinct for non-loaders
            same = loading[:, :, None] & loading[:, None, :] & (food_cell[:, :, None] == food_cell[:, None, :])
            group = (same * self._level[:, None, :]).sum(axis=2)  # levels of the loaders at one's food
            e_idx, a_idx = np.nonzero(loading)
            cell = food_cell[e_idx, a_idx]
            food = field[e_idx, cell]
            success = group[e_idx, a_idx] >= food
            won = self._level[e_idx, a_idx] * food  # lbforaging: float(a.level * food) / float(group * spawned)
            if self.normalize_reward:
                with np.errstate(divide="ignore", invalid="ignore"):
                    paid = won.astype(np.float64) / (group[e_idx, a_idx] * self._spawned[e_idx]).astype(np.float64)
            else:
                paid = won.astype(np.float64)
            rewards[e_idx, a_idx] = np.where(success, paid, 0.0 - self.penalty)
            if success.any():
                e_ok, c_ok = e_idx[success], cell[success]
                self._food_level[e_ok, self._slot[e_ok, c_ok]] = 0
                field[e_ok, c_ok] = 0
                self._slot[e_ok, c_ok] = -1
        self._steps += 1
        return rewards

    # ------------------------------------------------------------------ VecEnv API
    def step_wait(self) -> DictStepReturn:
        """Step every field with the stored actions; a field whose food is all collected, or that reached a limit, starts anew.

        :return: observations (dict batch), team rewards ``(n_envs,)`` float32, dones ``(n_envs,)`` bool and
            infos: ``agent_rewards`` ``(n_agents,)`` float32, ``TimeLimit.truncated``, and in finished fields
            ``terminal_observation``, whose mask allows only NONE when the food was all collected.
        """
        agent_rewards = self._simulate(self._pending_actions()).astype(np.float32)
        finished = ~(self._food_level > 0).any(axis=1)  # field.sum() == 0
        at_limit = self._steps >= self.max_episode_steps
        cut = self._steps >= self.time_limit if self.time_limit is not None else np.zeros_like(finished)
        # gymma: a TimeLimit cut is a truncation; the env's own limit is one unless the task is finished.
        truncated = cut | (at_limit & ~finished)
        dones = truncated | finished
        obs = self._observe()
        infos: list[dict[str, Any]] = [
            {"agent_rewards": agent_rewards[e], "TimeLimit.truncated": bool(truncated[e])} for e in range(self.num_envs)
        ]
        obs = self._auto_reset(obs, dones, infos)
        for e in np.flatnonzero(dones & ~truncated):  # the adapter leaves terminated agents only the no-op
            mask = infos[e]["terminal_observation"]["action_mask"]
            mask[:] = 0
            mask[:, NONE] = 1
        return obs, self._team_reward(agent_rewards), dones, infos

    # ------------------------------------------------------------------ state access
    def get_state(self, env_idx: int) -> dict[str, Any]:
        """Copy out the state of one field.

        :param env_idx: field index.
        :return: players' ``row``, ``col``, ``level`` (``(n_agents,)``, env order), ``field``
            (``(rows, cols)`` food levels, 0 for none), ``food_spawned`` (the normaliser:
            total level of the food spawned this episode) and ``steps``.
        """
        e = env_idx
        R, C = self.field_size
        field = self._field[e].reshape(R + 2, C + 2)[1:-1, 1:-1].copy()
        return {
            "row": self._row[e].copy(),
            "col": self._col[e].copy(),
            "level": self._level[e].copy(),
            "field": field,
            "food_spawned": int(self._spawned[e]),
            "steps": int(self._steps[e]),
        }

    def set_state(self, env_idx: int, **state: Any) -> dict[str, np.ndarray]:
        """Overwrite the state of one field (keys of :meth:`get_state`; missing ones are kept).

        A new ``field`` also sets ``food_spawned`` to its total unless that is given too. Players
        may share a cell (lbforaging's moves allow it). States the spawn never makes and lbforaging
        does not handle as the port does are refused.

        :param env_idx: field index.
        :param state: the new values.
        :return: that field's observation (dict without batch axis).
        :raises ValueError: for an unknown key, more food than ``max_num_food``, food on a
            player, on row 0 or column 0 (lbforaging's loading cannot find it there) or two food
            items with a cell next to both (within 2 steps of each other).
        """
        if not is_int(env_idx) or not 0 <= env_idx < self.num_envs:
            raise ValueError(f"env_idx must be in [0, {self.num_envs}), got {env_idx!r}.")
        e = int(env_idx)
        known = {"row", "col", "level", "field", "food_spawned", "steps"}
        if set(state) - known:
            raise ValueError(f"Unknown state keys {sorted(set(state) - known)}. Fix: use the keys of get_state().")
        R, C = self.field_size
        current = self.get_state(e)
        new = {**current, **state}
        row, col, level = (np.asarray(new[k], dtype=np.int64).reshape(self.n_agents) for k in ("row", "col", "level"))
        if ((row < 0) | (row >= R) | (col < 0) | (col >= C)).any():
            raise ValueError(f"Players must stand on the {R}x{C} field.")
        field = np.asarray(new["field"], dtype=np.int64)
        if field.shape != (R, C) or (field < 0).any():
            raise ValueError(f"field must be a ({R}, {C}) array of non-negative food levels.")
        fr, fc = np.nonzero(field)
        if fr.size > self.n_food:
            raise ValueError(f"{fr.size} food items exceed max_num_food={self.n_food}.")
        if (fr == 0).any() or (fc == 0).any():
            raise ValueError("Food on row 0 or column 0 is not covered (lbforaging's adjacent_food_location skips it).")
        if (field[row, col] > 0).any():
            raise ValueError("A player stands on food. Fix: put food and players in different cells.")
        d = np.abs(fr[:, None] - fr[None, :]) + np.abs(fc[:, None] - fc[None, :])
        if ((d <= 2) & ~np.eye(fr.size, dtype=bool)).any():
            raise ValueError("Two food items lie within 2 steps of each other (the spawn never does that).")
        self._row[e], self._col[e], self._level[e] = row, col, level
        self._put_food(e, [(int(r), int(c), int(field[r, c])) for r, c in zip(fr, fc, strict=True)])
        if "food_spawned" in state or "field" not in state:
            self._spawned[e] = int(new["food_spawned"])
        self._steps[e] = int(new["steps"])
        obs = self._observe()
        return {key: value[e].copy() for key, value in obs.items()}
