"""Planners: observation parsing, masks, Hungarian assignment, A* search, and real-env returns."""

from __future__ import annotations

from itertools import combinations

import numpy as np
import pytest

from sb3_qmix.envs.mpe2_versions import mpe2_module
from sb3_qmix.planners import (
    AStarPlanner,
    BasePlanner,
    HungarianPlanner,
    SimpleSpreadTask,
    TaskAdapter,
    WorldView,
    check_actions,
    get_task,
    hungarian_assignment,
    register_task,
)
from sb3_qmix.planners import tasks as tasks_module

simple_spread_v3 = mpe2_module("simple_spread")  # the installed mpe2 line's simple_spread (v3 in mpe2 1.1, v4 in 1.2)

NOOP, LEFT, RIGHT, DOWN, UP = range(5)
PLANNERS = {
    "hungarian_lead": lambda: HungarianPlanner(velocity_lead=True),
    "hungarian_naive": lambda: HungarianPlanner(velocity_lead=False),
    "astar": lambda: AStarPlanner(),
}


def stack_obs(obs: dict[str, np.ndarray], agents: list[str]) -> np.ndarray:
    """Per-agent observations in ``possible_agents`` order, with a batch axis: (1, N, obs_dim)."""
    return np.stack([obs[a] for a in agents])[None]


def make_obs(agent_pos, agent_vel, landmark_pos) -> np.ndarray:
    """Build simple_spread observations for one env by hand: (1, N, 6N)."""
    agent_pos, agent_vel, landmark_pos = (np.asarray(x, dtype=np.float64) for x in (agent_pos, agent_vel, landmark_pos))
    n = len(agent_pos)
    rows = []
    for i in range(n):
        others = [j for j in range(n) if j != i]
        rows.append(
            np.concatenate(
                [agent_vel[i], agent_pos[i], (landmark_pos - agent_pos[i]).ravel()]
                + [agent_pos[j] - agent_pos[i] for j in others]
                + [np.zeros(2) for _ in others]
            )
        )
    return np.stack(rows)[None].astype(np.float32)


def run_episodes(planner: BasePlanner | None, seeds: range, n_agents: int = 3) -> tuple[float, float]:
    """Drive real mpe2 simple_spread: mean team return and agent-pair collisions per episode."""
    env = simple_spread_v3.parallel_env(N=n_agents, max_cycles=25)
    rng = np.random.default_rng(0)
    returns, collisions = [], []
    for seed in seeds:
        obs, _ = env.reset(seed=seed)
        agents = env.possible_agents
        total, hits = 0.0, 0
        while env.agents:
            if planner is None:
                actions = rng.integers(0, 5, n_agents)
            else:
                actions = planner.predict({"obs": stack_obs(obs, agents)})[0][0]
            obs, rewards, _, _, _ = env.step({a: int(actions[i]) for i, a in enumerate(agents)})
            total += sum(rewards.values())
            world = env.unwrapped.world
            hits += sum(
                np.linalg.norm(a.state.p_pos - b.state.p_pos) < a.size + b.size for a, b in combinations(world.agents, 2)
            )
        returns.append(total)
        collisions.append(hits)
    return float(np.mean(returns)), float(np.mean(collisions))


# -- observation parsing --------------------------------------------------------------------


@pytest.mark.parametrize("n_agents", [1, 2, 3, 5])
def test_parse_matches_world_state(n_agents):
    env = simple_spread_v3.parallel_env(N=n_agents, max_cycles=25)
    obs, _ = env.reset(seed=n_agents)
    rng = np.random.default_rng(0)
    for _ in range(4):  # move so that velocities are non-zero
        obs, *_ = env.step({a: int(rng.integers(5)) for a in env.agents})
    view = SimpleSpreadTask().parse(stack_obs(obs, env.possible_agents))
    world = env.unwrapped.world
    assert view.agent_pos.shape == (1, n_agents, 2) and view.landmark_pos.shape == (1, n_agents, 2)
    np.testing.assert_allclose(view.agent_pos[0], [a.state.p_pos for a in world.agents], atol=1e-5)
    np.testing.assert_allclose(view.agent_vel[0], [a.state.p_vel for a in world.agents], atol=1e-5)
    np.testing.assert_allclose(view.landmark_pos[0], [lm.state.p_pos for lm in world.landmarks], atol=1e-5)
    assert np.abs(view.agent_vel).max() > 0


@pytest.mark.parametrize("action", range(5))
def test_dynamics_rollout_matches_mpe2(action):
    env = simple_spread_v3.parallel_env(N=1, max_cycles=25)  # one agent: no contact forces
    obs, _ = env.reset(seed=3)
    for warmup in (RIGHT, UP):  # start with some velocity
        obs, *_ = env.step({"agent_0": warmup})
    view = SimpleSpreadTask().parse(stack_obs(obs, env.possible_agents))
    dynamics = SimpleSpreadTask().dynamics
    predicted = dynamics.rollout(view.agent_pos[0, 0], view.agent_vel[0, 0], dynamics.action_dirs[action], 4)
    actual = []
    for step in range(4):
        env.step({"agent_0": action if step == 0 else NOOP})
        actual.append(env.unwrapped.world.agents[0].state.p_pos.copy())
    np.testing.assert_allclose(predicted, actual, atol=1e-5)
    assert dynamics.top_speed == pytest.approx(0.2)


def test_parse_rejects_wrong_obs_dim():
    task = SimpleSpreadTask()
    with pytest.raises(ValueError, match=r"obs_dim=17.*needs obs_dim=18"):
        task.parse(np.zeros((1, 3, 17), dtype=np.float32))
    with pytest.raises(ValueError, match=r"N=4 agents"):  # a 4-agent layout with only 3 agents stacked
        task.parse(np.zeros((1, 3, 24), dtype=np.float32))
    with pytest.raises(ValueError, match="n_envs, n_agents, obs_dim"):
        task.parse(np.zeros((3, 18), dtype=np.float32))


def test_parse_rejects_agents_out_of_order():
    obs = make_obs([[0.0, 0.0], [0.5, 0.2], [-0.4, 0.7]], np.zeros((3, 2)), [[1.0, 1.0], [0.0, -1.0], [-1.0, 0.3]])
    SimpleSpreadTask().parse(obs)  # consistent
    with pytest.raises(ValueError, match="possible_agents"):
        SimpleSpreadTask().parse(obs[:, [1, 0, 2]])


# -- task registry ----------------------------------------------------------------------------


def test_registry_lookup_and_error():
    assert isinstance(get_task("simple_spread_v3"), SimpleSpreadTask)
    assert isinstance(get_task(simple_spread_v3.parallel_env()), SimpleSpreadTask)
    custom = SimpleSpreadTask()
    assert get_task(custom) is custom
    with pytest.raises(ValueError, match=r"simple_tag_v3.*register_task\('simple_tag'"):
        get_task("simple_tag_v3")
    with pytest.raises(ValueError, match="metadata"):
        get_task(object())
    with pytest.raises(ValueError, match="register_task"):
        AStarPlanner(task="no_such_env_v0")


def test_registry_accepts_new_task():
    class MyTask(TaskAdapter):
        name = "my_task"

        def parse(self, obs: np.ndarray) -> WorldView:
            zeros = np.zeros(obs.shape[:2] + (2,))
            return WorldView(agent_pos=obs[..., :2], agent_vel=zeros, landmark_pos=obs[..., 2:4])

    register_task("my_task_v1", MyTask)
    try:
        planner = HungarianPlanner(task="my_task")
        actions, _ = planner.predict({"obs": np.array([[[0.5, 0.0, 0.0, 0.0]]])})  # right of its goal
        assert actions.tolist() == [[LEFT]]
    finally:
        del tasks_module._REGISTRY["my_task"]


def test_adapter_observation_if_available():
    adapter = pytest.importorskip("sb3_qmix.envs.adapter")
    env = adapter.ParallelEnvAdapter(simple_spread_v3.parallel_env(N=3, max_cycles=25))
    obs, _ = env.reset(seed=0)
    assert isinstance(get_task(env), SimpleSpreadTask)
    for make in PLANNERS.values():
        actions, _ = make().predict(obs)  # unbatched Dict straight from the env
        assert actions.shape == (3,) and env.action_space.contains(actions)


# -- predict interface and masks -------------------------------------------------------------


@pytest.mark.parametrize("name", list(PLANNERS))
def test_predict_batched_unbatched_and_mask(name):
    planner = PLANNERS[name]()
    env = simple_spread_v3.parallel_env(N=3, max_cycles=25)
    obs = np.concatenate([stack_obs(env.reset(seed=s)[0], env.possible_agents) for s in range(6)])  # (6, 3, 18)
    rng = np.random.default_rng(1)
    mask = (rng.random((6, 3, 5)) < 0.4).astype(np.int8)
    mask[..., 0] |= ~mask.any(axis=-1)  # keep at least one action per agent
    actions, state = planner.predict({"obs": obs, "action_mask": mask}, state="memory")
    assert actions.shape == (6, 3) and actions.dtype == np.int64 and state == "memory"
    check_actions(actions, mask)
    single, _ = planner.predict({"obs": obs[2], "action_mask": mask[2]})
    np.testing.assert_array_equal(single, actions[2])
    # masking out exactly the action chosen unmasked makes the planner pick another one
    free, _ = planner.predict({"obs": obs})
    blocked = np.ones((6, 3, 5), dtype=np.int8)
    np.put_along_axis(blocked, free[..., None], 0, axis=-1)
    second, _ = planner.predict({"obs": obs, "action_mask": blocked})
    assert (second != free).all()
    with pytest.raises(ValueError, match="no available action"):
        planner.predict({"obs": obs, "action_mask": np.zeros((6, 3, 5), dtype=np.int8)})


def test_check_actions_rejects_unavailable():
    mask = np.ones((2, 3, 5), dtype=np.int8)
    mask[1, 2, 4] = 0
    check_actions(np.zeros((2, 3), dtype=np.int64), mask)
    with pytest.raises(ValueError, match="agent 2 in env 1"):
        check_actions(np.array([[0, 0, 0], [0, 0, 4]]), mask)
    with pytest.raises(ValueError, match="not available"):
        check_actions(np.array([[0, 0, 5], [0, 0, 0]]), mask)


# -- Hungarian assignment ------------------------------------------------------------------------


def test_hungarian_assignment_is_optimal_not_greedy():
    # Nearest-first would send agent 0 to landmark 0 (0.9 away) and agent 1 to landmark 1 (3.0):
    # total 3.9. The optimum swaps them: 1.1 + 1.0 = 2.1.
    agents = np.array([[[0.1, 0.0], [2.0, 0.0]]])
    landmarks = np.array([[[1.0, 0.0], [-1.0, 0.0]]])
    assert hungarian_assignment(agents, landmarks).tolist() == [[1, 0]]


# -- direction and momentum guards (the paper's A* grid was transposed) ---------------------------


@pytest.mark.parametrize("name", list(PLANNERS))
@pytest.mark.parametrize(
    ("offset", "expected"), [((0.6, 0.1), LEFT), ((-0.6, -0.1), RIGHT), ((0.1, 0.6), DOWN), ((-0.1, -0.6), UP)]
)
def test_moves_towards_goal_in_the_right_direction(name, offset, expected):
    goal = np.array([0.2, -0.3])
    obs = make_obs([goal + offset], [[0.0, 0.0]], [goal])
    assert PLANNERS[name]().predict({"obs": obs})[0].tolist() == [[expected]]


@pytest.mark.parametrize("name", list(PLANNERS))
def test_noop_at_goal(name):
    obs = make_obs([[0.3, 0.3], [-0.5, 0.5], [0.5, -0.7]], np.zeros((3, 2)), [[0.3, 0.3], [-0.5, 0.5], [0.5, -0.7]])
    assert PLANNERS[name]().predict({"obs": obs})[0].tolist() == [[NOOP] * 3]


@pytest.mark.parametrize("name", ["hungarian_lead", "astar"])
def test_brakes_instead_of_overshooting(name):
    # 0.2 right of the goal but moving left at top speed: it will coast 0.8 further, so thrust right
    obs = make_obs([[0.2, 0.0]], [[-2.0, 0.0]], [[0.0, 0.0]])
    assert PLANNERS[name]().predict({"obs": obs})[0].tolist() == [[RIGHT]]
    # the naive policy overshoots: it keeps pushing left
    assert PLANNERS["hungarian_naive"]().predict({"obs": obs})[0].tolist() == [[LEFT]]


def test_astar_grid_axes():
    planner = AStarPlanner(bounds=(-1.0, 1.0), cell_size=0.1)
    G = planner.grid_size
    points = np.array([[0.73, -0.41], [-0.95, 0.05], [0.05, 0.95]])
    cells = planner.cell_of(points)
    assert np.abs(planner._centres[cells] - points).max() <= 0.05 + 1e-9  # centres are where the points are
    assert cells[0] // G > cells[1] // G  # ix grows with x ...
    assert cells[2] % G > cells[0] % G  # ... and iy with y
    # a path from right to left at fixed y only changes ix
    path = planner._search(
        int(planner.cell_of(np.array([0.55, 0.25]))),
        int(planner.cell_of(np.array([-0.45, 0.25]))),
        bytes(len(planner._tick_base) * planner._stride),
        0,
    )
    ix, iy = np.divmod(np.array(path), G)
    assert len(path) == 11 and (np.diff(ix) == -1).all() and (iy == iy[0]).all()


# -- A* search and reservations --------------------------------------------------------------------


def test_astar_search_avoids_reserved_cells():
    planner = AStarPlanner(bounds=(-1.0, 1.0), cell_size=0.1, horizon=40)
    G, S = planner.grid_size, planner._stride
    n_ticks = len(planner._tick_base)

    def wall_table(ix_from: int) -> tuple[bytes, list[int]]:
        wall = [ix * G + 10 for ix in range(ix_from, G)]  # cells at y ~ 0.05, x from ix_from on
        table = np.zeros(n_ticks * S, dtype=np.uint8)
        for t in range(n_ticks):
            table[t * S + np.array(wall)] = 1
        return table.tobytes(), wall

    start, goal = 12 * G + 5, 12 * G + 15  # straight across the wall
    table, wall = wall_table(11)  # free from ix = 10 down: two cells left of the start
    path = planner._search(start, goal, table, 0)
    assert path[0] == start and path[-1] == goal
    assert not set(path) & set(wall)
    assert all(b in planner._neighbours[a] for a, b in zip(path[:-1], path[1:], strict=True))  # 4-connected moves or waits
    assert len(path) - 1 == 10 + 2 * 2  # the shortest detour
    # reservations are soft: with no way around, it still gets there, crossing the wall once
    table, wall = wall_table(0)
    path = planner._search(start, goal, table, 0)
    assert path[-1] == goal and len(set(path) & set(wall)) == 1


def test_astar_routes_around_another_agent():
    planner = AStarPlanner()
    # agent 1 sits on its landmark, straight between agent 0 and agent 0's landmark
    agent_pos = np.array([[-0.6, 0.0], [0.0, 0.0]])
    goals = np.array([[0.6, 0.0], [0.0, 0.0]])
    (paths,), _ = planner.plan_paths(agent_pos[None], goals[None])
    assert paths[1] == [planner.cell_of(goals[1])]  # already there: stays
    route = planner._centres[paths[0]]
    assert paths[0][-1] == planner.cell_of(goals[0])
    assert np.linalg.norm(route - goals[1], axis=-1).min() >= 2 * 0.15  # never within collision distance


def test_astar_separates_agents_on_close_landmarks():
    planner = AStarPlanner()
    agent_pos = np.array([[-0.8, -0.5], [0.8, -0.5]])
    landmarks = np.array([[-0.05, 0.3], [0.05, 0.3]])  # closer than two agent radii
    _, (final_goals,) = planner.plan_paths(agent_pos[None], landmarks[None])
    assert np.linalg.norm(final_goals[0] - final_goals[1]) >= 2 * 0.15
    assert np.linalg.norm(final_goals - landmarks, axis=-1).min() < 0.05  # one agent still covers its landmark


def test_single_agent_astar_is_blind_to_the_others():
    # both agents are nearest to landmark 0; the coordinated planner splits them, the paper's
    # single-agent A* sends both there and plans straight through the other agent
    agent_pos = np.array([[-0.4, 0.0], [0.4, 0.0]])
    landmarks = np.array([[0.0, 0.0], [0.0, 0.9]])
    obs = make_obs(agent_pos, np.zeros((2, 2)), landmarks)
    single = AStarPlanner(coordinated=False)
    view = single.task.parse(obs)
    from sb3_qmix.planners.astar import nearest_landmarks

    np.testing.assert_allclose(nearest_landmarks(view)[0], [[0.0, 0.0], [0.0, 0.0]])
    coordinated_actions, _ = AStarPlanner().predict({"obs": obs})
    single_actions, _ = single.predict({"obs": obs})
    assert single_actions.tolist() == [[RIGHT, LEFT]]  # both head for landmark 0
    assert UP in coordinated_actions[0].tolist()  # one of them is sent to landmark 1 instead
    # and its paths ignore each other: agent 1 starts in agent 0's way and is not routed around
    (paths,), _ = single.plan_paths(np.array([[-0.6, 0.0], [0.0, 0.0]])[None], np.array([[0.6, 0.0], [0.0, 0.0]])[None])
    route = single._centres[paths[0]]
    assert np.linalg.norm(route - [0.0, 0.0], axis=-1).min() < 0.1


def test_astar_never_falls_back_to_random(monkeypatch):
    def forbidden(*args, **kwargs):
        raise AssertionError("planners must not use randomness")

    for name in ("default_rng", "randint", "choice", "random", "rand"):
        monkeypatch.setattr(np.random, name, forbidden)
    env = simple_spread_v3.parallel_env(N=3, max_cycles=25)
    obs = np.concatenate([stack_obs(env.reset(seed=s)[0], env.possible_agents) for s in range(4)])
    starved = AStarPlanner(max_expansions=1)  # budget spent: still a deterministic move towards the goal
    for planner in (AStarPlanner(), starved):
        first, _ = planner.predict({"obs": obs})
        np.testing.assert_array_equal(planner.predict({"obs": obs})[0], first)
    goal_side = make_obs([[0.6, 0.1]], [[0.0, 0.0]], [[0.0, 0.0]])
    assert starved.predict({"obs": goal_side})[0].tolist() == [[LEFT]]


# -- end to end on the real environment ------------------------------------------------------------


def test_planners_beat_random_on_simple_spread():
    seeds = range(20)
    random_return, _ = run_episodes(None, seeds)
    naive_return, _ = run_episodes(HungarianPlanner(velocity_lead=False), seeds)
    lead_return, lead_collisions = run_episodes(HungarianPlanner(velocity_lead=True), seeds)
    astar_return, astar_collisions = run_episodes(AStarPlanner(), seeds)
    assert naive_return > random_return + 20
    assert lead_return > naive_return
    assert astar_return > lead_return  # the target, checked in full by benchmarks/planners.py
    assert astar_collisions < lead_collisions


def test_astar_scales_to_more_agents():
    astar_return, astar_collisions = run_episodes(AStarPlanner(), range(3), n_agents=5)
    random_return, _ = run_episodes(None, range(3), n_agents=5)
    assert astar_return > random_return + 50 and astar_collisions < 5


def test_random_planner_is_uniform_over_available_actions_only():
    from sb3_qmix.planners import RandomPlanner

    mask = np.zeros((200, 2, 5), dtype=np.int8)
    mask[:, 0, [1, 3]] = 1
    mask[:, 1, :] = 1
    actions, _ = RandomPlanner(seed=0).predict({"action_mask": mask})
    assert set(actions[:, 0].tolist()) == {1, 3}
    assert set(actions[:, 1].tolist()) == {0, 1, 2, 3, 4}
    single, _ = RandomPlanner(seed=0).predict({"action_mask": mask[0]})
    assert single.shape == (2,)
