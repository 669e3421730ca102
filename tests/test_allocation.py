"""Allocation mode without a language model: the prompt, constrained decoding, A* executing an
allocation, the allocation memory, and server answers that are not valid allocations."""

from __future__ import annotations

import itertools
import sys
from pathlib import Path

import numpy as np
import pytest

from sb3_qmix.planners import AStarPlanner, OpenAIPlanner, PlannerError
from sb3_qmix.planners.allocation import AllocationExecutor, AllocationPrompt, check_allocation, decode_allocation
from sb3_qmix.planners.greedy import hungarian_assignment
from sb3_qmix.planners.prompts import AnswerParseError

sys.path.insert(0, str(Path(__file__).parent))
from test_server_planner import FakeServer, _obs  # noqa: E402  (the scripted loopback server)

pytestmark = pytest.mark.usefixtures("no_network")


@pytest.fixture
def server() -> object:
    fake = FakeServer()
    yield fake
    fake.close()


def test_prompt_states_the_pairing_costs_and_nothing_else() -> None:
    obs = _obs(n_agents=4, seed=3)["obs"]
    view = AStarPlanner().task.parse(obs)
    prompt = AllocationPrompt().render(view, 0)
    assert prompt.instructions.startswith("Give each of the 4 agents its own landmark (1-4)")
    rows = prompt.state.splitlines()
    assert len(rows) == 4
    dist = np.rint(np.linalg.norm(view.agent_pos[0][:, None] - view.landmark_pos[0][None], axis=-1) * 100).astype(int)
    for i, row in enumerate(rows):
        label, cells = row.split(":")
        assert int(label) == i + 1
        pairs = [tuple(int(x) for x in cell.split("=")) for cell in cells.split()]
        assert sorted(k for k, _ in pairs) == [1, 2, 3, 4]  # every landmark once, with its distance
        assert all(d == dist[i, k - 1] for k, d in pairs)
        assert [d for _, d in pairs] == sorted(dist[i].tolist())  # the agent's own row sorted, nearest first
    assert "agent" not in prompt.state  # no answer lines, no assignment: only the cost rows
    plain = AllocationPrompt(ranked=False)
    assert plain.version == "ap1" and plain.describe(view, 0).splitlines()[0] == "1: " + " ".join(map(str, dist[0]))


def test_answer_round_trip_and_invalid_answers() -> None:
    prompt = AllocationPrompt()
    assert prompt.format_answer([2, 0, 1]) == "agent 1: 3\nagent 2: 1\nagent 3: 2"
    assert prompt.parse_answer("agent 1: 3\nagent 2: 1\nagent 3: 2", 3, 3).tolist() == [2, 0, 1]
    assert prompt.parse_answer('```json\n{"landmarks": [2, 3, 1]}\n```', 3, 3).tolist() == [1, 2, 0]
    assert prompt.parse_answer("agent 1: landmark 2\nagent 2: 1\nagent 3: 3", 3, 3).tolist() == [1, 0, 2]
    with pytest.raises(AnswerParseError, match="does not exist"):
        prompt.parse_answer("agent 1: 4\nagent 2: 1\nagent 3: 2", 3, 3)
    with pytest.raises(AnswerParseError, match="given to two agents"):
        prompt.parse_answer("agent 1: 1\nagent 2: 1\nagent 3: 2", 3, 3)
    with pytest.raises(AnswerParseError, match="exactly once"):
        prompt.parse_answer("agent 1: 1\nagent 3: 2", 3, 3)
    assert check_allocation([0, 0, 1], 2).tolist() == [0, 0, 1]  # more agents than landmarks: repeats allowed


@pytest.mark.parametrize("decoding", ["sequential", "joint"])
@pytest.mark.parametrize("n", [3, 5, 8])
def test_constrained_decoding_is_always_a_valid_allocation(decoding: str, n: int) -> None:
    rng = np.random.default_rng(n)
    scores = rng.normal(size=(50, n, n)) * 5
    scores[:10, :, 0] += 100.0  # every agent wants landmark 1: only one may have it
    allocation = decode_allocation(scores, decoding)
    assert allocation.shape == (50, n)
    assert all(sorted(row) == list(range(n)) for row in allocation.tolist())


def test_joint_decoding_is_the_most_likely_allocation() -> None:
    rng = np.random.default_rng(0)
    scores = rng.normal(size=(20, 4, 4)) * 3
    logp = scores - np.logaddexp.reduce(scores, axis=-1, keepdims=True)
    for e, row in enumerate(decode_allocation(scores, "joint")):
        best = max(itertools.permutations(range(4)), key=lambda p: sum(logp[e, i, k] for i, k in enumerate(p)))
        assert tuple(row) == best
    # sequential: agent 1 keeps its favourite, later agents take the best free landmark
    scores = np.array([[[5.0, 4.0, 0.0], [6.0, 0.0, 1.0], [0.0, 0.0, 9.0]]])
    assert decode_allocation(scores, "sequential").tolist() == [[0, 2, 1]]
    assert decode_allocation(scores, "joint").tolist() == [[1, 0, 2]]


def test_astar_executes_a_given_allocation() -> None:
    from sb3_qmix.envs import ParallelEnvAdapter, make_parallel_env

    planner = AStarPlanner()
    env = ParallelEnvAdapter(make_parallel_env("simple_spread_v3", dict(N=3, max_cycles=40)))  # either mpe2 line
    obs, _ = env.reset(seed=1)
    batch = {k: v[None] for k, v in obs.items()}
    view = planner.task.parse(batch["obs"])
    optimal = hungarian_assignment(view.agent_pos, view.landmark_pos)
    # the Hungarian assignment given explicitly is what A* does on its own
    given = planner.plan_assigned(batch["obs"], batch["action_mask"], optimal)
    np.testing.assert_array_equal(given, planner.predict(batch)[0])
    other = np.roll(optimal, 1, axis=1)  # a different, valid allocation: each agent must reach *its* landmark
    for _ in range(40):
        actions = planner.plan_assigned(obs["obs"][None], obs["action_mask"][None], other)[0]
        obs, _, terminated, truncated, _ = env.step(actions)
        if terminated or truncated:
            break
    view = planner.task.parse(obs["obs"][None])
    reached = np.linalg.norm(view.agent_pos[0] - view.landmark_pos[0][other[0]], axis=-1)
    assert reached.max() < 0.25, reached
    with pytest.raises(ValueError, match="landmarks outside"):
        planner.plan_assigned(batch["obs"], batch["action_mask"], np.array([[0, 1, 3]]))


def test_allocation_is_kept_for_k_calls_and_renewed_for_a_new_world() -> None:
    calls: list[int] = []

    def allocate(envs: np.ndarray) -> np.ndarray:
        calls.append(len(envs))
        return np.tile(np.arange(3), (len(envs), 1))

    executor = AllocationExecutor("simple_spread", allocate_every=3)
    world = _obs(n_envs=2, seed=0)
    for _ in range(5):
        executor.plan(world["obs"], world["action_mask"], allocate)
    assert calls == [2, 2]  # asked at calls 1 and 4, each allocation used 3 times at most
    executor.plan(_obs(n_envs=1, seed=5)["obs"], world["action_mask"][:1], allocate)  # other landmarks: a new episode
    assert calls == [2, 2, 1]
    executor.plan(world["obs"][1:], world["action_mask"][1:], allocate)  # a subset of the worlds: still remembered
    assert calls == [2, 2, 1]
    executor.plan(world["obs"][1:], world["action_mask"][1:], allocate)  # its 4th use: asked again
    assert calls == [2, 2, 1, 1]


def _alloc_planner(url: str, **kwargs: object) -> OpenAIPlanner:
    kwargs = {"timeout": 10.0, "max_retries": 1, "backoff": 0.01, "mode": "allocate", **kwargs}
    return OpenAIPlanner(url, model="test-model", **kwargs)  # type: ignore[arg-type]


def test_server_allocation_is_executed_by_astar(server: FakeServer) -> None:
    server.script = [("ok", "agent 1: 2\nagent 2: 3\nagent 3: 1")]
    planner = _alloc_planner(server.url)
    obs = _obs()
    actions, _ = planner.predict(obs)
    assert planner.allocator is not None and planner.allocator.last_allocation.tolist() == [[1, 2, 0]]
    expected = AStarPlanner().plan_assigned(obs["obs"], obs["action_mask"], np.array([[1, 2, 0]]))
    np.testing.assert_array_equal(actions, expected)
    assert server.bodies[0]["messages"][-1]["content"].startswith("Give each of the 3 agents")


@pytest.mark.parametrize(
    "answer", ["agent 1: 1\nagent 2: 1\nagent 3: 2", "agent 1: 4\nagent 2: 1\nagent 3: 2", "[1, 2]", "go left"]
)
def test_server_answer_that_is_no_allocation_is_a_counted_failure(server: FakeServer, answer: str) -> None:
    server.default = ("ok", answer)
    planner = _alloc_planner(server.url)
    with pytest.raises(PlannerError):
        planner.predict(_obs())
    assert planner.stats["invalid"] == 2 and planner.stats["failures"] == 1  # retried once, then given up


def test_server_allocation_schema(server: FakeServer) -> None:
    server.script = [("ok", '{"landmarks": [3, 1, 2]}')]
    planner = _alloc_planner(server.url, response_format="json_schema")
    planner.predict(_obs())
    schema = server.bodies[0]["response_format"]["json_schema"]["schema"]["properties"]["landmarks"]
    assert schema["items"] == {"enum": [1, 2, 3]} and schema["uniqueItems"] and schema["minItems"] == 3
