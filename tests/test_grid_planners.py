"""Grid experts on the real RWARE and LBF envs: they solve the tiny tasks, obey the dynamics, plug into QMIX."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment
from stable_baselines3.common.logger import configure

from sb3_qmix import QMIX, ExpertExplorationCallback
from sb3_qmix.envs import ParallelEnvAdapter, make_ma_vec_env
from sb3_qmix.envs.gymma import make_gymma
from sb3_qmix.planners import LbfPlanner, RandomPlanner, RwarePlanner, get_task
from sb3_qmix.planners.lbf import LbfWorld
from sb3_qmix.planners.rware import FORWARD, LEFT, NOOP, RIGHT, _first_action

pytest.importorskip("rware")
pytest.importorskip("lbforaging")

RWARE = "rware:rware-tiny-2ag-v2"
LBF = "lbforaging:Foraging-8x8-2p-2f-coop-v3"


def _play(key: str, planner, seed: int, **kwargs) -> tuple[float, int, list[int]]:
    """:return: team return, steps, and the steps at which a reward came"""
    adapter = ParallelEnvAdapter(make_gymma(key, **kwargs), check_seeding=False)
    obs, _ = adapter.reset(seed=seed)
    total, rewarded = 0.0, []
    for t in range(1, 100_000):
        actions, _ = planner.predict(obs)
        obs, reward, terminated, truncated, _ = adapter.step(actions)
        total += reward
        if reward > 0:
            rewarded.append(t)
        if terminated or truncated:
            return total, t, rewarded
    raise AssertionError("no episode end")


def test_rware_expert_delivers_steadily_and_random_does_not():
    expert, random = RwarePlanner(), RandomPlanner(seed=0)
    for seed in range(2):
        deliveries, _, _ = _play(RWARE, expert, seed, max_steps=150)
        assert deliveries >= 6  # about one delivery per 12 steps for the pair (31 per 500 steps measured)
    assert _play(RWARE, random, 0, max_steps=150)[0] <= 1


def test_rware_expert_never_stalls_with_four_robots():
    # four robots in the tiny warehouse meet head-on in one-cell corridors; priorities alone dead-lock
    _, _, rewarded = _play("rware:rware-tiny-4ag-v2", RwarePlanner(), 0, max_steps=400)
    gaps = np.diff([0, *rewarded, 400])
    assert len(rewarded) >= 30 and gaps.max() < 60


def test_rware_robot_moves_obey_heading_and_shelves():
    parallel = make_gymma(RWARE)
    adapter = ParallelEnvAdapter(parallel, check_seeding=False)
    obs, _ = adapter.reset(seed=3)
    planner = RwarePlanner()
    env = parallel.env.unwrapped
    for _ in range(120):
        actions, info = planner.plan_env(obs["state"], obs["action_mask"])
        for path in info["paths"]:
            # consecutive poses differ by one RWARE move: stay, a 90-degree turn, or one cell ahead
            for a, b in zip(path, path[1:], strict=False):
                (ca, da), (cb, db) = divmod(a, 4), divmod(b, 4)
                assert (ca == cb) or (da == db), "moved and turned in one step"
        before = [(a.x, a.y, a.dir) for a in env.agents]
        obs, *_ = adapter.step(actions)
        for i, agent in enumerate(env.agents):
            if actions[i] == FORWARD:
                assert (agent.x, agent.y) != before[i][:2], "a planned move was stopped"
            if agent.carrying_shelf is not None:
                # a loaded robot never stands on another standing shelf
                assert env.grid[1, agent.y, agent.x] == agent.carrying_shelf.id


def test_first_action_reads_turns_and_moves():
    up, right, down = 0, 3, 1
    assert _first_action([5 * 4 + up, 5 * 4 + right]) == RIGHT
    assert _first_action([5 * 4 + right, 5 * 4 + up]) == LEFT
    assert _first_action([5 * 4 + down, 6 * 4 + down]) == FORWARD
    assert _first_action([5 * 4 + down]) == NOOP


def test_rware_distances_count_turns():
    planner = RwarePlanner()
    adapter = ParallelEnvAdapter(make_gymma(RWARE), check_seeding=False)
    obs, _ = adapter.reset(seed=0)
    world = planner.task.parse_state(obs["state"], 2)
    target = 0 * world.n_cols + 3  # (x=3, y=0), a highway cell
    dist = planner.distances(world, (target,), None)
    start = 0 * world.n_cols + 0  # (x=0, y=0): three cells to the left of the target
    assert dist[start * 4 + 3] == 3  # facing right: three forwards
    assert dist[start * 4 + 2] == 5  # facing left: two turns first


def test_lbf_expert_solves_coop_foraging_and_random_does_not():
    expert = LbfPlanner()
    for seed in range(10):
        total, steps, _ = _play(LBF, expert, seed)
        assert total == pytest.approx(1.0) and steps < 50  # all food collected: a real termination
    assert _play(LBF, RandomPlanner(seed=0), 0)[0] < 0.5


def test_lbf_expert_groups_agents_by_level():
    # three agents, items of levels up to the sum of two: groups must add up
    expert = LbfPlanner()
    for seed in range(5):
        assert _play("lbforaging:Foraging-8x8-3p-2f-v3", expert, seed)[0] == pytest.approx(1.0)


def test_lbf_loads_only_with_the_whole_group_adjacent():
    parallel = make_gymma(LBF)
    adapter = ParallelEnvAdapter(parallel, check_seeding=False)
    obs, _ = adapter.reset(seed=0)
    env = parallel.env.unwrapped
    planner = LbfPlanner()
    while True:
        actions, _ = planner.predict(obs)
        if (actions == 5).any():
            assert (actions == 5).all()  # coop: every food item needs both agents
            for player in env.players:
                assert env.adjacent_food(*player.position) > 0
        obs, _, terminated, truncated, _ = adapter.step(actions)
        if terminated or truncated:
            break


def test_predict_batches_checks_inputs_and_task():
    vec = make_ma_vec_env(LBF, n_envs=3, seed=0)
    obs = vec.reset()
    planner = LbfPlanner(vec)  # the task is read from the env
    actions, _ = planner.predict(obs)
    assert actions.shape == (3, 2) and actions.dtype == np.int64
    single, _ = planner.predict({k: v[1] for k, v in obs.items()})
    np.testing.assert_array_equal(single, actions[1])
    with pytest.raises(ValueError, match="global 'state'"):
        planner.predict({"obs": obs["obs"]})
    with pytest.raises(ValueError, match="not an LBF global state"):
        planner.predict({"state": np.zeros((3, 7)), "action_mask": obs["action_mask"]})
    with pytest.raises(TypeError, match="needs a RwareTask"):
        RwarePlanner("lbforaging")
    assert type(get_task("rware")).__name__ == "RwareTask"


@pytest.mark.parametrize("key", [RWARE, LBF])
def test_grid_experts_drive_expert_exploration_without_failures(key):
    planner, kwargs = (RwarePlanner(), {"max_steps": 30}) if key == RWARE else (LbfPlanner(), {})
    model = QMIX("MlpPolicy", key, env_kwargs=kwargs, ensemble_size=2, learning_starts=30, batch_size=2, seed=0,
                 policy_kwargs=dict(hidden_dim=16))  # fmt: skip
    callback = ExpertExplorationCallback(planner, warmup_steps=0, uncertainty_threshold=0.0, max_query_fraction=1.0)
    model.learn(total_timesteps=70, callback=callback)
    assert callback.n_expert_steps > 0 and callback.n_failures == 0


class _AlwaysLoad(LbfPlanner):
    """An LBF expert that always plans LOAD (action 5)."""

    def plan_env(self, state, action_mask):
        return np.full(action_mask.shape[0], 5, dtype=np.int64), {}


def test_masked_grid_action_is_a_failure_and_never_taught():
    model = QMIX("MlpPolicy", LBF, ensemble_size=2, learning_starts=30, batch_size=2, seed=0,
                 policy_kwargs=dict(hidden_dim=16))  # fmt: skip
    callback = ExpertExplorationCallback(_AlwaysLoad(), warmup_steps=0, uncertainty_threshold=0.0, max_query_fraction=1.0)
    model.set_logger(configure(None, []))
    callback.init_callback(model)
    callback.on_training_start({}, {})  # installs the expert hook, as learn() does
    obs = model.env.reset()
    obs["action_mask"][:] = 1
    obs["action_mask"][0, 1, 5] = 0  # agent 1 of env 0 cannot load
    # predict returns the planned action as it is, not the first available one (no-op) in its place
    planned, _ = callback.planner.predict(obs)
    assert planned[0].tolist() == [5, 5]
    model._last_obs = obs
    before = callback.n_failures
    agents = np.zeros((1, 2), dtype=np.int64)
    with pytest.warns(RuntimeWarning, match="not available under its action mask"):
        executed, used = model.expert_hook(obs, agents, np.ones(1, np.float32))
    assert callback.n_failures == before + 1, "the masked expert action counts as a failure"
    assert not used.any(), "and is not stored as an expert label"
    np.testing.assert_array_equal(executed, agents)  # the agents' own actions are executed


def test_runs_on_grid_envs_are_compared_with_their_grid_expert():
    from sb3_qmix.experiments.evaluation import reference_returns, scripted_reference
    from sb3_qmix.planners import HungarianPlanner, LbfPlanner, RwarePlanner

    kinds = {env: type(scripted_reference(env)[1]) for env in ("simple_spread_v3", RWARE, LBF)}
    assert kinds == {"simple_spread_v3": HungarianPlanner, RWARE: RwarePlanner, LBF: LbfPlanner}
    assert scripted_reference("two_step_v0") is None
    refs = reference_returns(LBF, None, n_eval_episodes=3, seed=0)
    assert refs["scripted"] == pytest.approx(1.0) and refs["random"] < 0.5, refs


def _allocation_key(planner: LbfPlanner, world, blocked, choice) -> tuple[int, float, float]:
    """The allocator's objective for one agent -> food map, solved from scratch (no memo)."""
    sides = planner._sides(world, blocked)
    starts = [world.cell(int(r), int(c)) for r, c in world.pos]
    served, together, total = 0, 0.0, 0.0
    for f in set(choice):
        members = [i for i in range(len(choice)) if choice[i] == f]
        if not sides[f]:
            return (0, float("inf"), float("inf"))
        cost = np.array([[min(planner.distances(world, cell, blocked)[starts[i]], 1e6) for cell in sides[f]] for i in members])
        rows, cols = linear_sum_assignment(cost)
        if int(world.level[[members[r] for r in rows]].sum()) >= int(world.food[f, 2]):
            served, together = served + 1, together + float(cost[rows, cols].max())
        total += float(cost[rows, cols].sum())
    return (-served, together, total)


@pytest.mark.parametrize("n_agents,n_food", [(2, 2), (3, 3), (4, 5)])
def test_lbf_allocation_is_the_first_best_map_of_all(n_agents, n_food):
    # the allocator solves each (food, members) group once; its pick must still be the first map,
    # in itertools.product order, with the best (served, together, total) key of all n_food**n maps
    rng = np.random.default_rng(n_agents)
    planner = LbfPlanner()
    for _ in range(8):
        cells = rng.choice(15 * 15, n_agents + n_food, replace=False)
        rc = np.stack(np.divmod(cells, 15), 1)
        food = np.concatenate([rc[:n_food], rng.integers(1, 2 * n_agents, (n_food, 1))], 1)
        world = LbfWorld(15, 15, food, rc[n_food:], rng.integers(1, 4, n_agents))
        blocked = np.zeros(15 * 15, dtype=bool)
        blocked[cells[:n_food]] = True
        food_of, _, _ = planner.allocate(world, blocked)
        maps = list(itertools.product(range(n_food), repeat=n_agents))
        keys = [_allocation_key(planner, world, blocked, c) for c in maps]
        assert tuple(food_of) == maps[keys.index(min(keys))]
