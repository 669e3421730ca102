"""VecRware against rware 2.0 itself: step by step (random and expert actions), collisions, seeding, refusals."""

from __future__ import annotations

import warnings
from collections import Counter
from typing import Any

import gymnasium as gym
import networkx as nx
import numpy as np
import pytest
from stable_baselines3.common.vec_env import DummyVecEnv, VecMonitor

pytest.importorskip("rware")

from rware.warehouse import Direction, ObservationType, RewardType  # noqa: E402

from sb3_qmix.envs import (  # noqa: E402
    VecRware,
    has_vectorized_port,
    make_ma_vec_env,
    rware_moves,  # noqa: E402
)
from sb3_qmix.envs.grid_states import rware_state  # noqa: E402
from sb3_qmix.envs.rware_moves import nx_committed, resolve_moves  # noqa: E402
from sb3_qmix.envs.vec_rware import rware_port_kwargs, rware_port_problem  # noqa: E402
from sb3_qmix.planners import RwarePlanner  # noqa: E402

_STEP = {0: (0, -1), 1: (0, 1), 2: (-1, 0), 3: (1, 0)}


def _warehouses(ref: DummyVecEnv) -> list[Any]:
    return [monitor.env.parallel_env.env.unwrapped for monitor in ref.envs]


def _situations(wh: Any, actions: np.ndarray) -> Counter:
    """Collision situations of one rware step, read from rware's own objects (independent of the port)."""
    n_rows, n_cols = wh.grid_size
    starts = [(a.x, a.y) for a in wh.agents]
    at = {s: i for i, s in enumerate(starts)}
    targets, out = [], Counter()
    for agent, action in zip(wh.agents, actions, strict=True):
        start = (agent.x, agent.y)
        if action != 1:
            targets.append(start)
            continue
        dx, dy = _STEP[agent.dir.value]
        t = (min(max(agent.x + dx, 0), n_cols - 1), min(max(agent.y + dy, 0), n_rows - 1))
        if t == start:
            out["wall"] += 1
        elif agent.carrying_shelf is not None and wh.grid[1, t[1], t[0]]:
            other = at.get(t)
            if other is None or wh.agents[other].carrying_shelf is None:
                out["loaded_into_shelf"] += 1
                t = start
        targets.append(t)
    moving = [i for i in range(len(starts)) if targets[i] != starts[i]]
    for i in moving:
        j = at.get(targets[i])
        if j is None:
            continue
        if targets[j] == starts[i]:
            out["swap"] += 1  # counted once per robot of the pair
        elif j in moving:
            out["chain"] += 1
        else:
            out["into_standing_robot"] += 1
    for k in Counter(targets[i] for i in moving).values():
        if k > 1:
            out["contested"] += 1
    # Cycles of 3 or more robots (4 on a grid).
    for i in moving:
        seen, j = [], i
        while j is not None and j not in seen and j in moving:
            seen.append(j)
            j = at.get(targets[j])
        if j == i and len(seen) >= 3 and i == min(seen):
            out["cycle3+"] += 1
    return out


def _compare(ref_out: tuple, port_out: tuple, n_envs: int) -> None:
    obs, rew, done, info = ref_out
    p_obs, p_rew, p_done, p_info = port_out
    np.testing.assert_array_equal(p_done, done)
    np.testing.assert_array_equal(p_rew, rew)
    for key in obs:
        np.testing.assert_array_equal(p_obs[key], obs[key], err_msg=key)
    for e in range(n_envs):
        np.testing.assert_array_equal(p_info[e]["agent_rewards"], info[e]["agent_rewards"])
        assert p_info[e]["TimeLimit.truncated"] == info[e]["TimeLimit.truncated"]
        assert ("terminal_observation" in p_info[e]) == ("terminal_observation" in info[e])
        if "terminal_observation" in info[e]:
            for key, value in info[e]["terminal_observation"].items():
                np.testing.assert_array_equal(p_info[e]["terminal_observation"][key], value, err_msg=key)
            assert p_info[e]["episode"]["r"] == pytest.approx(info[e]["episode"]["r"])
            assert p_info[e]["episode"]["l"] == info[e]["episode"]["l"]


def _pair(gym_id: str, n_envs: int, seed: int, **env_kwargs: Any) -> tuple[DummyVecEnv, VecMonitor]:
    ref = make_ma_vec_env(f"rware:{gym_id}", n_envs=n_envs, seed=seed, env_kwargs=env_kwargs or None, vectorized=False)
    port = make_ma_vec_env(f"rware:{gym_id}", n_envs=n_envs, seed=seed, env_kwargs=env_kwargs or None, vectorized=True)
    assert isinstance(ref, DummyVecEnv) and isinstance(port.venv, VecRware)
    return ref, port


CASES = [
    ("rware-tiny-2ag-v2", dict(max_steps=80)),
    ("rware-tiny-4ag-v2", dict(max_steps=80, reward_type=RewardType.GLOBAL)),
    ("rware-tiny-4ag-v2", dict(max_steps=80, reward_type=RewardType.TWO_STAGE, max_inactivity_steps=40)),
    ("rware-tiny-12ag-v2", dict(max_steps=60)),  # crowded: queues, swaps, contested cells
    ("rware-small-6ag-v2", dict(max_steps=60, sensor_range=2, normalised_coordinates=True)),
]


@pytest.mark.parametrize(("gym_id", "kwargs"), CASES)
def test_random_actions_match_rware_step_by_step(gym_id: str, kwargs: dict) -> None:
    n_envs, n_steps = 3, 240
    ref, port = _pair(gym_id, n_envs, seed=11, **kwargs)
    obs = ref.reset()
    p_obs = port.reset()
    for key in obs:
        np.testing.assert_array_equal(p_obs[key], obs[key])
    rng = np.random.default_rng(5)
    n_agents = port.get_attr("n_agents")[0]
    seen: Counter = Counter()
    for _ in range(n_steps):
        # Half the actions FORWARD: more moves, more queues and collisions than uniform actions.
        actions = np.where(rng.random((n_envs, n_agents)) < 0.5, 1, rng.integers(0, 5, (n_envs, n_agents)))
        for wh, a in zip(_warehouses(ref), actions, strict=True):
            seen += _situations(wh, a)
        out = ref.step(actions)
        _compare(out, port.step(actions), n_envs)
    assert seen["contested"] + seen["chain"] + seen["swap"] > 0, seen
    if gym_id == "rware-tiny-12ag-v2":
        for kind in ("swap", "chain", "contested", "loaded_into_shelf", "into_standing_robot", "wall"):
            assert seen[kind] > 0, (kind, seen)


@pytest.mark.parametrize("gym_id", ["rware-tiny-2ag-v2", "rware-tiny-4ag-v2"])
@pytest.mark.parametrize("reward_type", [RewardType.INDIVIDUAL, RewardType.TWO_STAGE])
def test_expert_actions_match_rware_step_by_step(gym_id: str, reward_type: RewardType) -> None:
    n_envs, n_steps = 2, 150
    ref, port = _pair(gym_id, n_envs, seed=3, max_steps=100, reward_type=reward_type)
    planner = RwarePlanner()
    obs = ref.reset()
    port.reset()
    seen: Counter = Counter()
    rewards = np.zeros(n_envs)
    for _ in range(n_steps):
        actions, _ = planner.predict(obs)
        for wh, a in zip(_warehouses(ref), actions, strict=True):
            seen += _situations(wh, a)
        out = ref.step(actions)
        _compare(out, port.step(actions), n_envs)
        obs = out[0]
        rewards += out[1]
    assert (rewards >= 2).all(), rewards  # deliveries (and put-downs) happened in every world
    assert gym_id == "rware-tiny-2ag-v2" or seen["chain"] > 0, seen  # the expert queues its robots


def _set_both(wh: Any, port: VecRware, robots: list[tuple[int, int, int, int]], queue: list[int]) -> None:
    """Put robots ``(x, y, direction, carried shelf id or 0)`` into rware's warehouse and world 0 of the port."""
    for shelf in wh.shelfs:  # shelves back home
        shelf.x, shelf.y = port._home_x[shelf.id - 1], port._home_y[shelf.id - 1]
    for agent, (x, y, d, carry) in zip(wh.agents, robots, strict=True):
        agent.x, agent.y, agent.dir = x, y, Direction(d)
        agent.carrying_shelf = wh.shelfs[carry - 1] if carry else None
        if carry:
            wh.shelfs[carry - 1].x, wh.shelfs[carry - 1].y = x, y
    wh.request_queue = [wh.shelfs[i - 1] for i in queue]
    wh._recalc_grid()
    x, y, d, carry = (np.array(v) for v in zip(*robots, strict=True))
    port.set_state(
        0, x=x, y=y, direction=d, carrying=carry, shelf_x=[s.x for s in wh.shelfs], shelf_y=[s.y for s in wh.shelfs],
        request_queue=queue,
    )  # fmt: skip


UP, DOWN, LEFT, RIGHT = 0, 1, 2, 3


S1, S2 = 1, 2  # the shelves standing at (1, 1) and (2, 1): ids count non-highway cells row by row

# Hand-built collision situations on the tiny warehouse (11 rows x 10 columns; highways in columns 0, 3,
# 4, 5, 6, 9 and rows 0, 9, 10): robots ``(x, y, direction, carried shelf)``, actions, and who moves.
SCENARIOS: dict[str, tuple[list, list[int], list[bool] | None]] = {
    "cycle4": ([(0, 9, RIGHT, 0), (1, 9, DOWN, 0), (1, 10, LEFT, 0), (0, 10, UP, 0)], [1] * 4, [True] * 4),
    "cycle4_with_tail": ([(0, 9, RIGHT, 0), (1, 9, DOWN, 0), (1, 10, LEFT, 0), (0, 10, UP, 0), (0, 8, DOWN, 0)],
                         [1] * 5, [True] * 4 + [False]),
    "swap": ([(3, 0, RIGHT, 0), (4, 0, LEFT, 0)], [1, 1], [False, False]),
    "swap_with_tail": ([(3, 0, RIGHT, 0), (4, 0, LEFT, 0), (2, 0, RIGHT, 0)], [1, 1, 1], [False] * 3),
    "chain": ([(3, 0, RIGHT, 0), (4, 0, RIGHT, 0), (5, 0, RIGHT, 0)], [1, 1, 1], [True] * 3),
    "chain_into_staying": ([(3, 0, RIGHT, 0), (4, 0, RIGHT, 0), (5, 0, UP, 0)], [1, 1, 1], [False] * 3),
    # Two robots into one empty cell: the component holds all 3 nodes (networkx's insertion order).
    "contested_pair": ([(3, 0, RIGHT, 0), (5, 0, LEFT, 0)], [1, 1], [True, False]),
    "contested_pair_swapped": ([(5, 0, LEFT, 0), (3, 0, RIGHT, 0)], [1, 1], [True, False]),
    "three_into_one": ([(3, 0, RIGHT, 0), (5, 0, LEFT, 0), (4, 1, UP, 0)], [1, 1, 1], None),
    "longer_queue_wins": ([(3, 0, RIGHT, 0), (5, 0, LEFT, 0), (6, 0, LEFT, 0)], [1, 1, 1], [False, True, True]),
    # The same conflicts while other robots drive into empty cells: the component holds under half of
    # the graph's nodes, so networkx walks a set (the port's pure-Python fallback).
    "contested_small_component": ([(3, 0, RIGHT, 0), (5, 0, LEFT, 0), (0, 2, DOWN, 0), (0, 5, DOWN, 0),
                                   (9, 2, DOWN, 0), (9, 5, DOWN, 0), (6, 9, DOWN, 0), (9, 9, UP, 0)], [1] * 8, None),
    "contested_small_component_2": ([(6, 6, UP, 0), (6, 4, DOWN, 0), (0, 2, DOWN, 0), (0, 5, DOWN, 0),
                                     (9, 2, DOWN, 0), (9, 5, DOWN, 0), (5, 9, DOWN, 0), (9, 9, UP, 0)], [1] * 8, None),
    "loaded_into_shelf": ([(1, 0, DOWN, S2)], [1], [False]),
    "unloaded_under_shelf": ([(1, 0, DOWN, 0)], [1], [True]),
    "loaded_into_loaded_leaving": ([(0, 1, RIGHT, S2), (1, 1, RIGHT, S1)], [1, 1], [True, True]),
    "wall": ([(0, 0, UP, 0), (9, 0, RIGHT, 0)], [1, 1], [False, False]),
}  # fmt: skip


@pytest.mark.parametrize("name", list(SCENARIOS))
def test_hand_built_collisions_match_rware(name: str) -> None:
    robots, actions, moves = SCENARIOS[name]
    gym_id = f"rware-tiny-{len(robots)}ag-v2"
    raw = gym.make(gym_id, disable_env_checker=True).unwrapped
    raw.reset(seed=0)
    assert (raw.grid[1, 1, 1], raw.grid[1, 1, 2]) == (S1, S2) or any(a.y == 1 for a in raw.agents)
    port = VecRware(n_envs=1, seed=0, **rware_port_kwargs(gym_id))
    port.reset()
    _set_both(raw, port, robots, queue=[s.id for s in raw.request_queue])
    before = [(a.x, a.y) for a in raw.agents]
    obs, _, _, _, _ = raw.step(actions)
    after = [(a.x, a.y) for a in raw.agents]
    p_obs, _, _, _ = port.step(np.array([actions]))
    state = port.get_state(0)
    assert [(int(x), int(y)) for x, y in zip(state["x"], state["y"], strict=True)] == after
    assert list(state["direction"]) == [a.dir.value for a in raw.agents]
    assert list(state["carrying"]) == [a.carrying_shelf.id if a.carrying_shelf else 0 for a in raw.agents]
    np.testing.assert_array_equal(p_obs["obs"][0], np.stack(obs))
    if moves is not None:  # and rware did what the rule says
        assert [b != a for b, a in zip(before, after, strict=True)] == moves


def _nx_reference(starts: list, targets: list) -> list[bool]:
    """rware 2.0's own collision code (Warehouse.step), on a list of edges."""
    G = nx.DiGraph()
    for s, t in zip(starts, targets, strict=True):
        G.add_edge(s, t)
    at = {s: i for i, s in enumerate(starts)}
    committed = set()
    for comp in [G.subgraph(c).copy() for c in nx.weakly_connected_components(G)]:
        try:
            cycle = nx.algorithms.find_cycle(comp)
            if len(cycle) == 2:
                continue
            committed.update(at[edge[0]] for edge in cycle)
        except nx.NetworkXNoCycle:
            committed.update(at[v] for v in nx.algorithms.dag_longest_path(comp) if v in at)
    return [i in committed for i in range(len(starts))]


def _ring(x0: int, y0: int, w: int, h: int, clockwise: bool) -> list[tuple[int, int]]:
    """The cells around a ``w x h`` block from ``(x0, y0)``, in driving order."""
    ring = [(x0 + i, y0) for i in range(w)] + [(x0 + w - 1, y0 + j) for j in range(1, h)]
    ring += [(x0 + i, y0 + h - 1) for i in range(w - 2, -1, -1)] + [(x0, y0 + j) for j in range(h - 2, 0, -1)]
    return ring if clockwise else ring[::-1]


def test_collision_rule_matches_networkx_on_random_crowds(monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(0)
    W = H = 5
    cell_x, cell_y = np.arange(W * H) % W, np.arange(W * H) // W
    fallbacks = []
    real = rware_moves.nx_committed
    monkeypatch.setattr(rware_moves, "nx_committed", lambda s, t: fallbacks.append(1) or real(s, t))
    kinds: Counter = Counter()
    for _ in range(800):
        n = int(rng.integers(2, 14))
        edges: dict[tuple[int, int], tuple[int, int]] = {}
        if rng.random() < 0.3:  # a ring of 4 or 6 robots driving round (random other robots may cut in)
            w, h = (2, 2) if rng.random() < 0.6 else (3, 2)
            ring = _ring(int(rng.integers(0, W - w + 1)), int(rng.integers(0, H - h + 1)), w, h, rng.random() < 0.5)
            edges = {cell: ring[(k + 1) % len(ring)] for k, cell in enumerate(ring)}
        free = [c for c in range(W * H) if (c % W, c // W) not in edges]
        for c in rng.choice(free, max(n - len(edges), 0), replace=False):
            x, y = int(c % W), int(c // W)
            dx, dy = _STEP[int(rng.integers(4))] if rng.random() < 0.8 else (0, 0)
            edges[(x, y)] = (min(max(x + dx, 0), W - 1), min(max(y + dy, 0), H - 1))
        order = rng.permutation(len(edges))  # robot order decides networkx's ties
        starts = [list(edges)[i] for i in order]
        targets = [edges[s] for s in starts]
        n = len(starts)
        expected = _nx_reference(starts, targets)
        assert nx_committed(starts, targets) == expected
        own = np.array([[y * W + x for x, y in starts]])
        tcell = np.array([[y * W + x for x, y in targets]])
        occupant = {int(c): i for i, c in enumerate(own[0])}
        nxt = np.array([[i if tcell[0, i] == own[0, i] else occupant.get(int(tcell[0, i]), -1) for i in range(n)]])
        assert resolve_moves(nxt, tcell, cell_x, cell_y, own)[0].tolist() == expected, (starts, targets)
        moving = [t for s, t in zip(starts, targets, strict=True) if s != t]
        kinds["contested"] += len(moving) - len(set(moving))
        for i in range(n):  # cycles of 3 or more robots, counted at their first robot
            seen, j = [], i
            while j is not None and j not in seen and targets[j] != starts[j]:
                seen.append(j)
                j = occupant.get(int(tcell[0, j]))
            if len(seen) >= 3 and j == i and i == min(seen):
                kinds["cycle3+"] += 1
                assert all(expected[k] for k in seen)  # a cycle longer than 2 always moves
    print(f"{dict(kinds)}, set-order fallbacks: {len(fallbacks)}")  # shown with pytest -s
    assert fallbacks and kinds["contested"] > 0  # both tie orders were exercised
    assert kinds["cycle3+"] > 0


def test_spaces_and_attributes_match_the_adapter() -> None:
    for gym_id, kwargs in [("rware-tiny-2ag-v2", {}), ("rware-small-4ag-v2", dict(sensor_range=3, max_steps=None))]:
        ref, port = _pair(gym_id, 2, 0, **kwargs)
        assert port.observation_space == ref.observation_space
        assert port.action_space == ref.action_space
        for attr in ("n_agents", "n_actions", "possible_agents", "max_episode_length", "entity_layout", "obs_dim"):
            assert port.get_attr(attr) == ref.get_attr(attr), attr
        assert port.get_attr("metadata")[0]["name"] == "rware"


def test_time_limit_and_inactivity_are_truncations() -> None:
    for kwargs, end in [(dict(max_steps=9), 9), (dict(max_steps=50, max_inactivity_steps=7), 7)]:
        ref, port = _pair("rware-tiny-2ag-v2", 2, 1, **kwargs)
        ref.reset()
        port.reset()
        for t in range(1, end + 1):
            out = ref.step(np.zeros((2, 2), dtype=np.int64))
            p_out = port.step(np.zeros((2, 2), dtype=np.int64))
            _compare(out, p_out, 2)
            assert p_out[2].all() == (t == end)
        assert all(info["TimeLimit.truncated"] and "terminal_observation" in info for info in p_out[3])
        assert port.venv.get_state(0)["steps"] == 0  # reset automatically


def test_seeded_worlds_replay_rware_resets() -> None:
    seed, n_envs = 40, 3
    port = VecRware(n_envs=n_envs, seed=seed, **rware_port_kwargs("rware-tiny-4ag-v2", dict(max_steps=3)))
    starts = [port.reset()["state"]]
    for _ in range(2):  # two more episodes: unseeded resets
        for _ in range(3):
            obs, _, dones, infos = port.step(np.zeros((n_envs, 4), dtype=np.int64))
        assert dones.all()
        starts.append(obs["state"])
    for e in range(n_envs):
        raw = gym.make("rware-tiny-4ag-v2", max_steps=3, disable_env_checker=True).unwrapped
        for k, start in enumerate(starts):
            raw.reset(seed=seed + e if k == 0 else None)
            np.testing.assert_array_equal(start[e], rware_state(raw))
    # seed() before reset() reseeds; other seeds give other warehouses.
    port.seed(seed)
    np.testing.assert_array_equal(port.reset()["state"], starts[0])
    other = VecRware(n_envs=n_envs, seed=seed + 100, **rware_port_kwargs("rware-tiny-4ag-v2")).reset()["state"]
    assert not np.array_equal(other, starts[0])


def test_expert_runs_on_the_port_unchanged_and_delivers() -> None:
    env = make_ma_vec_env("rware:rware-tiny-2ag-v2", n_envs=4, seed=0)
    assert isinstance(env.venv, VecRware)
    planner = RwarePlanner(env)
    obs, total = env.reset(), np.zeros(4)
    for _ in range(200):
        actions, _ = planner.predict(obs)
        obs, rewards, _, _ = env.step(actions)
        total += rewards
    assert (total >= 6).all(), total  # about 30 per 500 steps for the expert, 0 for random play


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (dict(observation_type=ObservationType.IMAGE), "observation_type"),
        (dict(observation_type=ObservationType.DICT), "observation_type"),
        (dict(observation_type=ObservationType.IMAGE_DICT), "observation_type"),
        (dict(layout="x.g\n..."), "layout"),
        (dict(render_mode="rgb_array"), "render"),
        (dict(max_episode_steps=20), "max_episode_steps"),
        (dict(reward_type=1), "RewardType"),
        (dict(reward_type="GLOBAL"), "RewardType"),  # rware would pay nothing: it compares with its members
        (dict(observation_type="FLATTENED"), "observation_type"),  # rware would give dict observations
        (dict(shelf_columns=2), "odd"),
    ],
)
def test_uncovered_variants_are_refused_or_fall_back(kwargs: dict, match: str) -> None:
    merged = rware_port_kwargs("rware:rware-tiny-2ag-v2", kwargs)
    assert merged is not None and match in rware_port_problem(merged)
    assert not has_vectorized_port("rware:rware-tiny-2ag-v2", kwargs)
    with pytest.raises(ValueError, match=f"(?s){match}.*vectorized=False"):
        make_ma_vec_env("rware:rware-tiny-2ag-v2", env_kwargs=kwargs, vectorized=True)
    if any(isinstance(kwargs.get(k), str) for k in ("reward_type", "observation_type")):
        VecRware(n_envs=1, **merged)  # VecRware's own API takes the names
    else:
        with pytest.raises(ValueError, match="vectorized=False"):
            VecRware(n_envs=1, **merged)


@pytest.mark.parametrize("vectorized", [None, True])
def test_messages_are_refused_before_any_fallback(vectorized: bool | None) -> None:
    """msg_bits > 0 makes the actions MultiDiscrete, which neither env path can give QMIX: one error, no fallback warning."""
    assert "msg_bits" in rware_port_problem(rware_port_kwargs("rware:rware-tiny-2ag-v2", dict(msg_bits=2)))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(ValueError, match="msg_bits=2 makes .*MultiDiscrete.*Fix: msg_bits=0"):
            make_ma_vec_env("rware:rware-tiny-2ag-v2", env_kwargs=dict(msg_bits=2), vectorized=vectorized)


def test_mean_aggregation_and_reward_names() -> None:
    kwargs = dict(max_steps=40, reward_type=RewardType.GLOBAL)
    ref = make_ma_vec_env("rware:rware-tiny-4ag-v2", 2, 0, kwargs, reward_aggregation="mean", vectorized=False)
    port = make_ma_vec_env("rware:rware-tiny-4ag-v2", 2, 0, kwargs, reward_aggregation="mean")
    merged = {**rware_port_kwargs("rware-tiny-4ag-v2", kwargs), "reward_type": "GLOBAL"}
    by_name = VecRware(n_envs=2, seed=0, reward_aggregation="mean", **merged)
    ref.reset(), port.reset(), by_name.reset()
    rng = np.random.default_rng(0)
    for _ in range(60):
        actions = rng.integers(0, 5, (2, 4))
        out = ref.step(actions)
        _compare(out, port.step(actions), 2)
        np.testing.assert_array_equal(by_name.step(actions)[1], out[1])


def test_default_builder_picks_the_port_and_falls_back_with_a_notice() -> None:
    assert isinstance(make_ma_vec_env("rware:rware-tiny-2ag-v2", n_envs=2).venv, VecRware)
    assert isinstance(make_ma_vec_env("rware-tiny-4ag-v2").venv, VecRware)  # a bare registered id too
    assert isinstance(make_ma_vec_env("rware:rware-tiny-2ag-v2", vectorized=False), DummyVecEnv)
    assert isinstance(make_ma_vec_env("simple_spread_v3"), DummyVecEnv)  # simple_spread's default is unchanged
    assert has_vectorized_port("rware:rware-tiny-2ag-v2") and has_vectorized_port("simple_spread_v3")
    assert has_vectorized_port("lbforaging:Foraging-8x8-2p-2f-coop-v3")  # VecLbf (tests/test_vec_lbf.py)
    with pytest.warns(UserWarning, match="observation_type.*original rware env"):
        env = make_ma_vec_env("rware:rware-tiny-2ag-v2", env_kwargs=dict(observation_type=ObservationType.IMAGE))
    assert isinstance(env, DummyVecEnv)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        make_ma_vec_env("rware:rware-tiny-2ag-v2")  # no notice when the port covers the variant


def test_vec_env_api_and_bad_actions() -> None:
    port = VecRware(n_envs=3, seed=0)
    port.reset()
    assert port.get_attr("n_agents", indices=[0, 2]) == [2, 2]
    assert port.env_method("get_state", 1, indices=[0])[0]["steps"] == 0
    assert port.env_is_wrapped(gym.Wrapper) == [False] * 3
    with pytest.raises(ValueError, match="indices=None"):
        port.set_attr("reward_aggregation", "mean", indices=[0])
    for bad, match in [(np.zeros((3, 3)), "3 x 2"), (np.full((3, 2), 5), r"\[0, 5\)"), (np.full((3, 2), 0.5), "integers")]:
        with pytest.raises(ValueError, match=match):
            port.step(bad)
    with pytest.raises(NotImplementedError, match="vectorized=False"):
        port.get_images()
    state = port.get_state(2)
    obs = port.set_state(2, **state)
    np.testing.assert_array_equal(obs["obs"], port._observe()["obs"][2])
    with pytest.raises(ValueError, match="share a cell"):
        port.set_state(0, x=np.zeros(2, dtype=np.int64), y=np.zeros(2, dtype=np.int64))


# Whole 500-step episodes (about 2 s each): the expert on tiny-4ag, random play on medium-6ag.
@pytest.mark.parametrize(("gym_id", "policy"), [("rware-tiny-4ag-v2", "expert"), ("rware-medium-6ag-v2", "random")])
def test_whole_episodes_match_rware(gym_id: str, policy: str) -> None:
    n_envs = 2
    ref, port = _pair(gym_id, n_envs, seed=21)
    obs = ref.reset()
    port.reset()
    planner, rng = RwarePlanner(), np.random.default_rng(1)
    n_agents = port.get_attr("n_agents")[0]
    for t in range(1, 502):  # step 501 is the first of the next episode
        if policy == "expert":
            actions = planner.predict(obs)[0]
        else:
            actions = np.where(rng.random((n_envs, n_agents)) < 0.5, 1, rng.integers(0, 5, (n_envs, n_agents)))
        out = ref.step(actions)
        _compare(out, port.step(actions), n_envs)
        obs = out[0]
        assert out[2].all() == (t == 500)
