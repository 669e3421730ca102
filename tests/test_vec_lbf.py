"""VecLbf against lbforaging 2.0: step by step (random and expert actions), copied states, edge cases, spawns, refusals."""

from __future__ import annotations

import warnings
from collections import Counter
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.vec_env import DummyVecEnv, VecMonitor

pytest.importorskip("lbforaging")

from sb3_qmix import QMIX  # noqa: E402
from sb3_qmix.envs import VecLbf, has_vectorized_port, make_ma_vec_env  # noqa: E402
from sb3_qmix.envs.grid_states import lbf_state  # noqa: E402
from sb3_qmix.envs.vec_lbf import lbf_port_kwargs, lbf_port_problem  # noqa: E402
from sb3_qmix.planners import LbfPlanner  # noqa: E402

LBF = "lbforaging:Foraging-8x8-2p-2f-coop-v3"
_STEP = {0: (0, 0), 1: (-1, 0), 2: (1, 0), 3: (0, -1), 4: (0, 1), 5: (0, 0)}


def _fields(ref: DummyVecEnv) -> list[Any]:
    return [monitor.env.parallel_env.env.unwrapped for monitor in ref.envs]


def _situations(env: Any, actions: np.ndarray) -> Counter:
    """What happens in one lbforaging step, read from lbforaging's own objects (independent of the port)."""
    out: Counter = Counter()
    starts = [p.position for p in env.players]
    valid = [
        int(a) if any(v.value == int(a) for v in env._valid_actions[p]) else 0
        for p, a in zip(env.players, actions, strict=True)
    ]
    out["invalid"] += sum(int(a) != v for a, v in zip(actions, valid, strict=True))
    targets = [(r + _STEP[a][0], c + _STEP[a][1]) for (r, c), a in zip(starts, valid, strict=True)]
    counts = Counter(targets)
    out["contested"] += sum(1 for t, k in counts.items() if k > 1 and t not in starts)
    out["into_staying"] += sum(
        1 for i, t in enumerate(targets) if t != starts[i] and t in starts and targets[starts.index(t)] == t
    )
    out["swap"] += sum(
        1 for i, t in enumerate(targets) if t != starts[i] and t in starts and targets[starts.index(t)] == starts[i]
    )
    ends = [t if counts[t] == 1 else s for s, t in zip(starts, targets, strict=True)]
    out["shared_cell"] += len(ends) - len(set(ends))
    loaders = [i for i, a in enumerate(valid) if a == 5]
    by_food: dict[tuple[int, int], list[int]] = {}
    for i in loaders:
        by_food.setdefault(env.adjacent_food_location(*starts[i]), []).append(i)
    for (fr, fc), group in by_food.items():
        ok = sum(env.players[i].level for i in group) >= env.field[fr, fc]
        out["load_ok" if ok else "load_failed"] += 1
        out["group_load"] += len(group) > 1 and ok
    if env.sight < max(env.field.shape):
        for p in env.players:
            top = (max(p.position[0] - env.sight, 0), max(p.position[1] - env.sight, 0))
            for q in env.players:
                rel = (q.position[0] - top[0], q.position[1] - top[1])
                inside = 0 <= rel[0] <= 2 * env.sight and 0 <= rel[1] <= 2 * env.sight
                out["unseen_player"] += not inside
                beyond = q.position[0] > p.position[0] + env.sight or q.position[1] > p.position[1] + env.sight
                out["seen_beyond_window"] += inside and beyond
    return out


def _compare(ref_out: tuple, port_out: tuple, n_envs: int, where: str = "") -> None:
    obs, rew, done, info = ref_out
    p_obs, p_rew, p_done, p_info = port_out
    np.testing.assert_array_equal(p_done, done, err_msg=where)
    np.testing.assert_array_equal(p_rew, rew, err_msg=where)
    for key in obs:
        np.testing.assert_array_equal(p_obs[key], obs[key], err_msg=f"{key} {where}")
    for e in range(n_envs):
        np.testing.assert_array_equal(p_info[e]["agent_rewards"], info[e]["agent_rewards"], err_msg=where)
        assert p_info[e]["TimeLimit.truncated"] == info[e]["TimeLimit.truncated"], where
        assert ("terminal_observation" in p_info[e]) == ("terminal_observation" in info[e]), where
        if "terminal_observation" in info[e]:
            for key, value in info[e]["terminal_observation"].items():
                np.testing.assert_array_equal(p_info[e]["terminal_observation"][key], value, err_msg=f"{key} {where}")
            assert p_info[e]["episode"]["r"] == pytest.approx(info[e]["episode"]["r"], abs=1e-5)
            assert p_info[e]["episode"]["l"] == info[e]["episode"]["l"]


def _pair(gym_id: str, n_envs: int, seed: int, **env_kwargs: Any) -> tuple[DummyVecEnv, VecMonitor]:
    ref = make_ma_vec_env(f"lbforaging:{gym_id}", n_envs, seed, env_kwargs or None, vectorized=False)
    port = make_ma_vec_env(f"lbforaging:{gym_id}", n_envs, seed, env_kwargs or None, vectorized=True)
    assert isinstance(ref, DummyVecEnv) and isinstance(port.venv, VecLbf)
    return ref, port


CASES = [
    ("Foraging-8x8-2p-2f-coop-v3", {}),
    ("Foraging-15x15-4p-4f-v3", dict(max_num_food=5)),  # 15x15-4p-5f: lbforaging 2.0 registers 1 to 4 foods
    ("Foraging-2s-8x8-2p-2f-coop-v3", {}),  # sight 2: windows clipped at the border
    ("Foraging-2s-10x10-3p-3f-v3", {}),
    ("Foraging-5x5-9p-1f-v3", {}),  # crowded: contested cells, swaps, shared cells
    ("Foraging-8x8-9p-4f-v3", dict(penalty=0.1)),  # failed loads cost the penalty
    ("Foraging-8x8-3p-2f-v3", dict(max_episode_steps=20, observe_agent_levels=False, normalize_reward=False)),
]


@pytest.mark.parametrize(("gym_id", "kwargs"), CASES)
def test_random_actions_match_lbforaging_step_by_step(gym_id: str, kwargs: dict) -> None:
    n_envs, n_steps = 3, 200
    ref, port = _pair(gym_id, n_envs, seed=11, **kwargs)
    obs, p_obs = ref.reset(), port.reset()
    for key in obs:
        np.testing.assert_array_equal(p_obs[key], obs[key])
    rng = np.random.default_rng(5)
    n_agents = port.get_attr("n_agents")[0]
    seen: Counter = Counter()
    for t in range(n_steps):
        # A third LOAD: more loads (and failed ones) than uniform actions.
        actions = np.where(rng.random((n_envs, n_agents)) < 0.3, 5, rng.integers(0, 6, (n_envs, n_agents)))
        for env, a in zip(_fields(ref), actions, strict=True):
            seen += _situations(env, a)
        out = ref.step(actions)
        _compare(out, port.step(actions), n_envs, f"t={t}")
        seen["episodes"] += int(out[2].sum())
        seen["terminated"] += sum(d and not i["TimeLimit.truncated"] for d, i in zip(out[2], out[3], strict=True))
    assert seen["episodes"] >= n_envs and seen["invalid"] > 0, seen
    if gym_id == "Foraging-5x5-9p-1f-v3":
        for kind in ("contested", "into_staying", "swap", "shared_cell", "load_ok", "group_load", "terminated"):
            assert seen[kind] > 0, (kind, seen)
    if "penalty" in kwargs:
        assert seen["load_failed"] > 0, seen
    if "-2s-" in gym_id:
        assert seen["unseen_player"] > 0, seen
    if gym_id == "Foraging-2s-10x10-3p-3f-v3":
        assert seen["seen_beyond_window"] > 0, seen  # lbforaging's unchecked upper bound, reproduced


@pytest.mark.parametrize(
    ("gym_id", "kwargs"),
    [("Foraging-8x8-2p-2f-coop-v3", {}), ("Foraging-8x8-3p-2f-v3", {}), ("Foraging-15x15-4p-4f-v3", dict(max_num_food=5))],
)
def test_expert_actions_match_lbforaging_over_whole_episodes(gym_id: str, kwargs: dict) -> None:
    n_envs = 3
    ref, port = _pair(gym_id, n_envs, seed=3, **kwargs)
    planner = LbfPlanner()
    obs = ref.reset()
    port.reset()
    returns: list[float] = []
    while len(returns) < 2 * n_envs:
        actions, _ = planner.predict(obs)
        out = ref.step(actions)
        _compare(out, port.step(actions), n_envs)
        obs = out[0]
        returns += [info["episode"]["r"] for info in out[3] if "episode" in info]
    assert np.mean(returns) > 0.8, returns  # the expert collects (nearly) all food


def _copy_reset_state(raw: Any, port: VecLbf, e: int) -> None:
    """Put the original env's current state into field ``e`` of the port."""
    port.set_state(
        e, row=[p.position[0] for p in raw.players], col=[p.position[1] for p in raw.players],
        level=[p.level for p in raw.players], field=np.asarray(raw.field), food_spawned=int(raw._food_spawned),
        steps=int(raw.current_step),
    )  # fmt: skip


@pytest.mark.parametrize("gym_id", ["Foraging-8x8-2p-2f-coop-v3", "Foraging-2s-10x10-3p-3f-v3", "Foraging-6x6-4p-2f-v3"])
def test_copied_reset_states_step_like_lbforaging(gym_id: str) -> None:
    # Independent of the spawn's random draws: the original's reset state copied into a port seeded otherwise.
    kwargs = lbf_port_kwargs(gym_id)
    port = VecLbf(n_envs=1, seed=999, **kwargs)
    port.reset()
    raw = gym.make(gym_id, disable_env_checker=True).unwrapped
    rng, planner = np.random.default_rng(0), LbfPlanner()
    seen: Counter = Counter()
    for episode in range(12):
        for p in raw.players:
            p.position = None
        raw_obs, _ = raw.reset(seed=100 + episode)
        _copy_reset_state(raw, port, 0)
        p_obs = port._observe()
        np.testing.assert_array_equal(p_obs["obs"][0], np.stack(raw_obs))
        np.testing.assert_array_equal(p_obs["state"][0], lbf_state(raw))
        expert = episode % 2 == 1
        for t in range(1, 100):
            if expert:
                actions = planner.predict({"state": p_obs["state"], "action_mask": p_obs["action_mask"]})[0][0]
            else:
                actions = rng.integers(0, 6, raw.n_agents)
            seen += _situations(raw, actions)
            raw_obs, rewards, done, _, _ = raw.step([int(a) for a in actions])
            p_obs, _, p_done, p_info = port.step(actions[None])
            where = f"episode {episode} step {t}"
            np.testing.assert_array_equal(p_info[0]["agent_rewards"], np.asarray(rewards, dtype=np.float32), err_msg=where)
            assert bool(p_done[0]) == done, where
            final = p_info[0]["terminal_observation"] if done else {k: v[0] for k, v in p_obs.items()}
            np.testing.assert_array_equal(final["obs"], np.stack(raw_obs), err_msg=where)
            np.testing.assert_array_equal(final["state"], lbf_state(raw), err_msg=where)
            if done:
                seen["finished" if raw.field.sum() == 0 else "cut"] += 1
                break
    assert seen["finished"] > 0 and seen["load_ok"] > 0, seen


def _set_both(
    raw: Any, port: VecLbf, players: list[tuple[int, int, int]], food: dict[tuple[int, int], int], steps: int = 0
) -> None:
    """Players ``(row, col, level)`` and food ``{(row, col): level}`` in lbforaging's env and field 0 of the port."""
    field = np.zeros(raw.field.shape, dtype=np.int32)
    for (r, c), level in food.items():
        field[r, c] = level
    for p, (r, c, level) in zip(raw.players, players, strict=True):
        p.position, p.level = (r, c), level
    raw.field = field
    raw._food_spawned = field.sum()
    raw.current_step = steps
    raw._gen_valid_moves()
    _copy_reset_state(raw, port, 0)


N, S, W, E, L, Z = 1, 2, 3, 4, 5, 0  # NORTH, SOUTH, WEST, EAST, LOAD, NONE (zero)
# Hand-built situations on 8x8 fields: players (row, col, level), food, actions, (rewarded players or None).
SCENARIOS: dict[str, tuple[list, dict, list[int]]] = {
    "contested_cell": ([(3, 3, 1), (3, 5, 1)], {(6, 6): 1}, [E, W]),
    "into_a_staying_player": ([(3, 3, 1), (3, 4, 1)], {(6, 6): 1}, [E, Z]),
    "into_a_loading_player": ([(5, 5, 1), (5, 6, 1)], {(6, 6): 3}, [E, L]),
    "swap": ([(3, 3, 1), (3, 4, 1)], {(6, 6): 1}, [E, W]),
    "chain_into_a_failed_move": ([(3, 2, 1), (3, 3, 1), (3, 5, 1)], {(6, 6): 1}, [E, E, W]),  # ends in a shared cell
    "follow_the_leader": ([(3, 2, 1), (3, 3, 1), (3, 4, 1)], {(6, 6): 1}, [E, E, E]),
    "into_the_border": ([(0, 0, 1), (7, 7, 1)], {(4, 4): 1}, [N, S]),
    "into_food": ([(4, 3, 1), (3, 4, 1)], {(4, 4): 1}, [E, S]),
    "load_without_food": ([(1, 1, 1), (6, 6, 1)], {(4, 4): 1}, [L, L]),
    "load_alone_enough": ([(4, 3, 2), (6, 6, 1)], {(4, 4): 2}, [L, Z]),
    "load_alone_too_weak": ([(4, 3, 1), (6, 6, 1)], {(4, 4): 2}, [L, Z]),
    "load_together": ([(4, 3, 1), (4, 5, 2)], {(4, 4): 3}, [L, L]),
    "adjacent_but_not_loading": ([(4, 3, 1), (4, 5, 2)], {(4, 4): 3}, [L, Z]),
    "two_groups_two_foods": ([(2, 1, 1), (2, 3, 1), (5, 4, 2), (5, 6, 1)], {(2, 2): 2, (5, 5): 3}, [L, L, L, L]),
    "food_next_to_the_top_row": ([(0, 3, 1), (1, 2, 1)], {(1, 3): 2}, [L, L]),  # loaders north and west of it
    "shared_cell_loaders": ([(4, 3, 1), (4, 3, 1)], {(4, 4): 2}, [L, L]),
    "last_food_on_the_last_step": ([(4, 3, 1), (4, 5, 1)], {(4, 4): 2}, [L, L]),
}


@pytest.mark.parametrize("name", list(SCENARIOS))
def test_hand_built_situations_match_lbforaging(name: str) -> None:
    players, food, actions = SCENARIOS[name]
    gym_id = f"Foraging-8x8-{len(players)}p-{max(len(food), 1)}f-v3"
    raw = gym.make(gym_id, disable_env_checker=True, penalty=0.25).unwrapped
    raw.reset(seed=0)
    port = VecLbf(n_envs=1, seed=0, **lbf_port_kwargs(gym_id, dict(penalty=0.25)))
    port.reset()
    steps = 49 if name == "last_food_on_the_last_step" else 3
    _set_both(raw, port, players, food, steps=steps)
    obs, rewards, done, _, _ = raw.step(actions)
    p_obs, p_rew, p_done, p_info = port.step(np.array([actions]))
    state = port.get_state(0) if not p_done[0] else None
    final = p_info[0].get("terminal_observation", {k: v[0] for k, v in p_obs.items()})
    np.testing.assert_array_equal(final["obs"], np.stack(obs))
    np.testing.assert_array_equal(final["state"], lbf_state(raw))
    np.testing.assert_array_equal(p_info[0]["agent_rewards"], np.asarray(rewards, dtype=np.float32))
    assert bool(p_done[0]) == done
    if state is not None:
        assert [(int(r), int(c)) for r, c in zip(state["row"], state["col"], strict=True)] == [p.position for p in raw.players]
        np.testing.assert_array_equal(state["field"], raw.field)
    # and lbforaging did what the scenario is named for
    positions = [p.position for p in raw.players]
    if name == "swap":
        assert positions == [(3, 4), (3, 3)]
    if name == "chain_into_a_failed_move":
        assert positions == [(3, 3), (3, 3), (3, 5)]
    if name in ("contested_cell", "into_a_staying_player", "into_the_border", "into_food"):
        assert positions == [tuple(p[:2]) for p in players]
    if name == "two_groups_two_foods":
        assert raw.field.sum() == 0 and all(r > 0 for r in rewards)
    if name in ("load_alone_too_weak",):
        assert rewards[0] == -0.25
    if name == "last_food_on_the_last_step":
        assert done and not p_info[0]["TimeLimit.truncated"]  # the task is finished: a termination
        assert list(final["action_mask"][:, 0]) == [1, 1] and final["action_mask"][:, 1:].sum() == 0


def test_time_limits_are_truncations_and_a_make_time_limit_cuts_first() -> None:
    for kwargs, length in (({}, 50), (dict(max_episode_steps=7), 7), (dict(max_episode_steps=80), 50)):
        ref, port = _pair("Foraging-8x8-2p-2f-coop-v3", 2, 0, **kwargs)
        assert port.get_attr("max_episode_length")[0] == length == ref.get_attr("max_episode_length")[0]
        ref.reset(), port.reset()
        for t in range(1, length + 1):
            out = ref.step(np.zeros((2, 2), dtype=np.int64))  # never load: the food stays
            _compare(out, port.step(np.zeros((2, 2), dtype=np.int64)), 2)
            assert out[2].all() == (t == length)
        assert all(info["TimeLimit.truncated"] for info in out[3])


def test_seeded_fields_replay_lbforaging_resets() -> None:
    seed, n_envs, gym_id = 40, 3, "Foraging-10x10-3p-3f-v3"
    port = VecLbf(n_envs=n_envs, seed=seed, **lbf_port_kwargs(gym_id, dict(max_episode_steps=2)))
    starts = [port.reset()["state"]]
    for _ in range(2):  # two more episodes: unseeded resets
        for _ in range(2):
            obs, _, dones, _ = port.step(np.zeros((n_envs, 3), dtype=np.int64))
        assert dones.all()
        starts.append(obs["state"])
    for e in range(n_envs):
        raw = gym.make(gym_id, disable_env_checker=True).unwrapped
        for k, start in enumerate(starts):
            for p in raw.players:
                p.position = None  # as GymmaParallelEnv does before a reset
            raw.reset(seed=seed + e if k == 0 else None)
            np.testing.assert_array_equal(start[e], lbf_state(raw))
    port.seed(seed)  # seed() before reset() reseeds
    np.testing.assert_array_equal(port.reset()["state"], starts[0])
    other = VecLbf(n_envs=n_envs, seed=seed + 100, **lbf_port_kwargs(gym_id)).reset()["state"]
    assert not np.array_equal(other, starts[0])


def _spawn_stats(states: np.ndarray, n_agents: int, n_food: int) -> dict[str, np.ndarray]:
    foods = states[:, 2 : 2 + 3 * n_food].reshape(-1, n_food, 3)
    players = states[:, 2 + 3 * n_food :].reshape(-1, n_agents, 3)
    return {
        "player_row": np.bincount(players[..., 0].astype(int).ravel() + 1, minlength=16),
        "player_level": np.bincount(players[..., 2].astype(int).ravel(), minlength=3),
        "food_row": np.bincount(foods[..., 0].astype(int).ravel() + 1, minlength=16),
        "food_level": np.bincount(foods[..., 2].astype(int).ravel(), minlength=7),
        "food_count": np.bincount((foods[..., 2] > 0).sum(axis=1), minlength=n_food + 1),
    }


def test_spawn_distribution_matches_lbforaging_over_many_resets() -> None:
    # Different seeds on the two sides: a statistical check of the spawn, beside the exact replay above.
    gym_id, n_resets = "Foraging-15x15-4p-4f-v3", 600
    kwargs = lbf_port_kwargs(gym_id, dict(max_num_food=5))
    port = VecLbf(n_envs=n_resets, seed=10_000, **kwargs)
    ported = port.reset()["state"]
    raw = gym.make(gym_id, max_num_food=5, disable_env_checker=True).unwrapped
    raw.reset(seed=0)
    original = []
    for _ in range(n_resets):
        for p in raw.players:
            p.position = None
        raw.reset()
        original.append(lbf_state(raw))
    a, b = _spawn_stats(ported, 4, 5), _spawn_stats(np.array(original), 4, 5)
    for key in a:
        pa, pb = a[key] / a[key].sum(), b[key] / b[key].sum()
        pooled = (a[key] + b[key]) / (a[key].sum() + b[key].sum())
        se = np.sqrt(pooled * (1 - pooled) * (1 / a[key].sum() + 1 / b[key].sum()))
        assert (np.abs(pa - pb) <= 4.5 * se + 1e-9).all(), (key, a[key], b[key])
    assert a["food_level"][0] == 0  # all five foods fit on 15x15


def test_expert_runs_on_the_port_unchanged_and_collects_everything() -> None:
    env = make_ma_vec_env(LBF, n_envs=4, seed=0)
    assert isinstance(env.venv, VecLbf)
    planner = LbfPlanner(env)  # the task is read from metadata["name"]
    obs, returns = env.reset(), []
    while len(returns) < 8:
        actions, _ = planner.predict(obs)
        obs, _, _, infos = env.step(actions)
        returns += [info["episode"]["r"] for info in infos if "episode" in info]
    assert np.allclose(returns, 1.0), returns


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (dict(grid_observation=True), "grid_observation"),
        (dict(render_mode="rgb_array"), "render"),
        (dict(field_size=(8, 9)), "non-square"),
        (dict(min_player_level=[1, 2, 3]), "min_player_level"),
        (dict(apply_api_compatibility=True), "not covered"),
    ],
)
def test_uncovered_variants_are_refused_or_fall_back(kwargs: dict, match: str) -> None:
    merged = lbf_port_kwargs(LBF, kwargs)
    assert merged is not None and match in lbf_port_problem(merged)
    assert not has_vectorized_port(LBF, kwargs)
    with pytest.raises(ValueError, match=f"(?s){match}.*vectorized=False"):
        make_ma_vec_env(LBF, env_kwargs=kwargs, vectorized=True)
    with pytest.raises(ValueError, match="vectorized=False"):
        VecLbf(n_envs=1, **merged)


def test_default_builder_picks_the_port_and_falls_back_with_a_notice() -> None:
    assert isinstance(make_ma_vec_env(LBF, n_envs=16).venv, VecLbf)
    assert isinstance(make_ma_vec_env("Foraging-15x15-4p-4f-v3").venv, VecLbf)  # a bare registered id too
    assert isinstance(make_ma_vec_env(LBF, vectorized=False), DummyVecEnv)
    with pytest.warns(UserWarning, match="its own VecEnv"):
        assert isinstance(make_ma_vec_env(LBF, vec_env_cls=DummyVecEnv), DummyVecEnv)
    assert has_vectorized_port(LBF) and has_vectorized_port(LBF, dict(max_episode_steps=30, sight=2))
    # (grid_observation=True falls back too, but lbforaging 2.0 cannot build it under gymnasium 1.x: Box shape error)
    with pytest.warns(UserWarning, match="render_mode.*original lbforaging env"), warnings.catch_warnings():
        warnings.filterwarnings("ignore", ".*not in the possible render_modes")  # gymnasium's
        env = make_ma_vec_env(LBF, env_kwargs=dict(render_mode="rgb_array"))
    assert isinstance(env, DummyVecEnv)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        make_ma_vec_env(LBF, env_kwargs=dict(max_episode_steps=50))  # no notice when the port covers the variant
    model = QMIX("MlpPolicy", LBF, seed=0)
    assert isinstance(model.env.venv, VecLbf) and model.n_envs == 8 and model.max_episode_length == 50


def test_mean_aggregation_and_spaces_match_the_adapter() -> None:
    ref = make_ma_vec_env(LBF, 2, 0, None, reward_aggregation="mean", vectorized=False)
    port = make_ma_vec_env(LBF, 2, 0, None, reward_aggregation="mean")
    assert port.observation_space == ref.observation_space and port.action_space == ref.action_space
    assert port.get_attr("entity_layout")[0] == ref.get_attr("entity_layout")[0]
    assert port.get_attr("possible_agents")[0] == ref.get_attr("possible_agents")[0]
    planner = LbfPlanner()
    obs = ref.reset()
    port.reset()
    for _ in range(60):
        actions, _ = planner.predict(obs)
        out = ref.step(actions)
        _compare(out, port.step(actions), 2)
        obs = out[0]


def test_vec_env_api_state_access_and_bad_input() -> None:
    port = VecLbf(n_envs=3, seed=0, **lbf_port_kwargs(LBF))
    port.reset()
    assert port.get_attr("n_agents", indices=[0, 2]) == [2, 2]
    assert port.env_method("get_state", 1, indices=[0])[0]["steps"] == 0
    assert port.env_is_wrapped(gym.Wrapper) == [False] * 3
    with pytest.raises(ValueError, match="indices=None"):
        port.set_attr("reward_aggregation", "mean", indices=[0])
    for bad, match in [(np.zeros((3, 3)), "3 x 2"), (np.full((3, 2), 6), r"\[0, 6\)"), (np.full((3, 2), 0.5), "integers")]:
        with pytest.raises(ValueError, match=match):
            port.step(bad)
    with pytest.raises(NotImplementedError, match="vectorized=False"):
        port.get_images()
    state = port.get_state(2)
    obs = port.set_state(2, **state)
    np.testing.assert_array_equal(obs["obs"], port._observe()["obs"][2])
    assert port.get_state(2)["food_spawned"] == state["food_spawned"]
    field = np.zeros((8, 8), dtype=np.int64)
    for bad_food, match in [
        ({(0, 3): 1}, "row 0"),
        ({(3, 3): 1, (4, 4): 1}, "within 2 steps"),
        ({(3, 3): 1, (3, 5): 1}, "within 2 steps"),
    ]:
        f = field.copy()
        for cell, level in bad_food.items():
            f[cell] = level
        with pytest.raises(ValueError, match=match):
            port.set_state(0, row=[6, 7], col=[6, 7], field=f)
    f = field.copy()
    f[6, 6] = 1
    with pytest.raises(ValueError, match="stands on food"):
        port.set_state(0, row=[6, 7], col=[6, 7], field=f)
    with pytest.raises(ValueError, match="Unknown state keys"):
        port.set_state(0, position=[0, 0])


@pytest.mark.parametrize("gym_id", ["Foraging-8x8-2p-2f-coop-v3", "Foraging-6x6-5p-3f-v3"])
def test_full_sight_shortcut_equals_the_windowed_observation(gym_id: str) -> None:
    fast = VecLbf(n_envs=8, seed=1, **lbf_port_kwargs(gym_id, dict(observe_agent_levels=gym_id.startswith("Foraging-8"))))
    assert fast._full_sight
    slow = VecLbf(n_envs=8, seed=1, **lbf_port_kwargs(gym_id, dict(observe_agent_levels=gym_id.startswith("Foraging-8"))))
    slow._full_sight = False  # the general path, which the -2s ids take
    obs, s_obs = fast.reset(), slow.reset()
    rng = np.random.default_rng(0)
    for _ in range(80):
        for key in obs:
            np.testing.assert_array_equal(s_obs[key], obs[key], err_msg=key)
        actions = rng.integers(0, 6, (8, fast.n_agents))
        obs, s_obs = fast.step(actions)[0], slow.step(actions)[0]


def _returns(gym_id: str, vectorized: bool, policy: str, episodes: int, seed: int, **kwargs: Any) -> np.ndarray:
    env = make_ma_vec_env(f"lbforaging:{gym_id}", episodes, seed, kwargs or None, vectorized=vectorized)
    obs, rng, planner = env.reset(), np.random.default_rng(seed), LbfPlanner()
    totals, done = np.zeros(episodes), np.zeros(episodes, dtype=bool)
    while not done.all():
        n_agents = env.action_space.shape[0]
        actions = planner.predict(obs)[0] if policy == "expert" else rng.integers(0, 6, (episodes, n_agents))
        obs, rewards, dones, _ = env.step(actions)
        totals += np.where(done, 0.0, rewards)
        done |= dones
    return totals


@pytest.mark.slow  # about 10 s in all: 100-episode samples of both envs on different seeds
@pytest.mark.parametrize(
    ("gym_id", "policy", "kwargs"),
    [
        ("Foraging-8x8-2p-2f-v3", "random", {}),
        ("Foraging-8x8-3p-2f-v3", "expert", {}),
        ("Foraging-15x15-4p-4f-v3", "random", dict(max_num_food=5)),
    ],
)
def test_returns_on_other_seeds_agree_within_their_confidence_intervals(gym_id: str, policy: str, kwargs: dict) -> None:
    ref = _returns(gym_id, False, policy, 100, 0, **kwargs)
    port = _returns(gym_id, True, policy, 100, 50_000, **kwargs)
    diff = abs(ref.mean() - port.mean())
    se = np.sqrt(ref.var(ddof=1) / ref.size + port.var(ddof=1) / port.size)
    assert diff <= 3 * se + 1e-9, (ref.mean(), port.mean(), se)
    assert ref.mean() > 0  # a sample with something to compare
