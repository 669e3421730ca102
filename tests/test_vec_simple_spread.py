"""VecSimpleSpread against the installed mpe2's simple_spread (v3 or v4): physics, observations, rewards, VecEnv API."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from stable_baselines3.common.vec_env import DummyVecEnv, VecMonitor

from sb3_qmix.envs.mpe2_versions import mpe2_module
from sb3_qmix.envs.vec_simple_spread import VecSimpleSpread

simple_spread = mpe2_module("simple_spread")  # the installed mpe2 line's simple_spread (v3 in mpe2 1.1, v4 in 1.2)

ATOL = 1e-5  # float32 tolerance (in practice the two implementations agree bit for bit)


def _mpe2_env(N: int, local_ratio: float = 0.5, max_cycles: int = 25):
    return simple_spread.parallel_env(N=N, local_ratio=local_ratio, max_cycles=max_cycles, continuous_actions=False)


def _mpe2_obs(env, obs: dict) -> np.ndarray:
    return np.stack([obs[a] for a in env.possible_agents])


def _mpe2_world_state(env) -> dict[str, Any]:
    world = env.unwrapped.world
    return {
        "agent_pos": np.stack([a.state.p_pos for a in world.agents]),
        "agent_vel": np.stack([a.state.p_vel for a in world.agents]),
        "landmark_pos": np.stack([lm.state.p_pos for lm in world.landmarks]),
    }


def _n_collisions(agent_pos: np.ndarray) -> int:
    d = np.linalg.norm(agent_pos[:, None] - agent_pos[None], axis=-1)
    return int(np.triu(d < 0.3, k=1).sum())


@pytest.mark.parametrize(("N", "local_ratio", "max_cycles"), [(1, 0.5, 25), (3, 0.5, 25), (5, 0.3, 17)])
def test_matches_mpe2_step_by_step(N: int, local_ratio: float, max_cycles: int) -> None:
    n_envs, n_episodes = 3, 10
    rng = np.random.default_rng(N)
    refs = [_mpe2_env(N, local_ratio, max_cycles) for _ in range(n_envs)]
    # Seeded differently from the mpe2 envs on purpose: every episode start comes from set_state.
    venv = VecSimpleSpread(n_envs=n_envs, N=N, local_ratio=local_ratio, max_cycles=max_cycles, seed=999)
    venv.reset()

    def sync(e: int, obs: dict) -> None:
        got = venv.set_state(e, **_mpe2_world_state(refs[e]))
        np.testing.assert_allclose(got["obs"], _mpe2_obs(refs[e], obs), rtol=0, atol=ATOL)
        np.testing.assert_allclose(got["state"], refs[e].state(), rtol=0, atol=ATOL)

    for e, ref in enumerate(refs):
        obs, _ = ref.reset(seed=100 * N + e)
        sync(e, obs)
    collisions, joint_steps = 0, 0
    for _ in range(n_episodes):
        for t in range(1, max_cycles + 1):
            actions = rng.integers(0, 5, (n_envs, N))
            v_obs, v_rew, v_done, v_info = venv.step(actions)
            joint_steps += n_envs
            for e, ref in enumerate(refs):
                obs, rew, term, trunc, _ = ref.step({a: int(actions[e, i]) for i, a in enumerate(ref.possible_agents)})
                ref_done = all(term.values()) or all(trunc.values())
                assert ref_done == (t == max_cycles)  # mpe2 itself truncates at max_cycles
                assert bool(v_done[e]) == ref_done, f"episode end differs at step {t}"
                assert not any(term.values())
                # Before an auto-reset the step's observation is only in terminal_observation.
                last = v_info[e]["terminal_observation"] if ref_done else {k: v[e] for k, v in v_obs.items()}
                np.testing.assert_allclose(last["obs"], _mpe2_obs(ref, obs), rtol=0, atol=ATOL)
                np.testing.assert_allclose(last["state"], ref.state(), rtol=0, atol=ATOL)
                assert v_rew[e] == pytest.approx(sum(rew.values()), abs=ATOL)
                if not ref_done:
                    world = _mpe2_world_state(ref)
                    for key, value in venv.get_state(e).items():
                        if key != "steps":
                            np.testing.assert_allclose(value, world[key], rtol=0, atol=1e-9)
                    collisions += _n_collisions(world["agent_pos"])
                else:
                    assert v_info[e]["TimeLimit.truncated"] is True
                    obs, _ = ref.reset()
                    sync(e, obs)
    assert joint_steps >= 500
    if N > 1:
        assert collisions > 0, "random actions never made agents collide; the contact/penalty path went untested"


def test_seeds_reproduce_mpe2_resets() -> None:
    N, n_envs, max_cycles, seed = 3, 2, 10, 7
    venv = VecSimpleSpread(n_envs=n_envs, N=N, max_cycles=max_cycles, seed=seed)
    refs = [_mpe2_env(N, max_cycles=max_cycles) for _ in range(n_envs)]
    v_obs = venv.reset()
    ref_obs = [ref.reset(seed=seed + e)[0] for e, ref in enumerate(refs)]
    rng = np.random.default_rng(0)
    n_resets = 0
    for _ in range(3 * max_cycles):
        for e, ref in enumerate(refs):
            np.testing.assert_allclose(v_obs["obs"][e], _mpe2_obs(ref, ref_obs[e]), rtol=0, atol=ATOL)
        actions = rng.integers(0, 5, (n_envs, N))
        v_obs, _, v_done, _ = venv.step(actions)
        for e, ref in enumerate(refs):
            ref_obs[e] = ref.step({a: int(actions[e, i]) for i, a in enumerate(ref.possible_agents)})[0]
            if v_done[e]:
                ref_obs[e] = ref.reset()[0]  # unseeded: both continue their seeded streams
                n_resets += 1
    for e, ref in enumerate(refs):
        np.testing.assert_allclose(v_obs["obs"][e], _mpe2_obs(ref, ref_obs[e]), rtol=0, atol=ATOL)
    assert n_resets == 3 * n_envs


def test_hand_computed_step() -> None:
    venv = VecSimpleSpread(n_envs=2, N=3, local_ratio=0.5, reward_aggregation="sum", seed=0)
    venv_mean = VecSimpleSpread(n_envs=2, N=3, local_ratio=0.5, reward_aggregation="mean", seed=0)
    venv.reset()
    venv_mean.reset()
    # Agents 0 and 1 overlap (distance 0.2 < 0.3); agent 2 is far away. Landmark 2 is 1 from agent 2.
    state: dict[str, Any] = {
        "agent_pos": np.array([[0.0, 0.0], [0.2, 0.0], [3.0, 0.0]]),
        "agent_vel": np.zeros((3, 2)),
        "landmark_pos": np.array([[0.0, 0.0], [0.2, 0.0], [3.0, 1.0]]),
    }
    for env in (venv, venv_mean):
        env.set_state(1, **state)
    obs, rew, done, _ = venv.step(np.array([[0, 0, 0], [0, 0, 4]]))
    _, rew_mean, _, _ = venv_mean.step(np.array([[0, 0, 0], [0, 0, 4]]))
    # Position integrates the old (zero) velocity, so the reward sees the set positions:
    # global = -(0 + 0 + 1); local = -1, -1, 0; per agent 0.5 * global + 0.5 * local.
    assert rew[1] == pytest.approx(-1.0 - 1.0 - 0.5, abs=1e-6)
    assert rew_mean[1] == pytest.approx((-1.0 - 1.0 - 0.5) / 3, abs=1e-6)
    assert not done.any()
    # Contact: force 100 * penetration (~0.1) pushes agents 0/1 apart; vel = force * dt = +-1.
    # Agent 2 pressed "up": vel = 5 * dt.
    o = obs["obs"][1]
    np.testing.assert_allclose(o[0, 0:2], [-1.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(o[1, 0:2], [1.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(o[2, 0:2], [0.0, 0.5], atol=1e-6)
    # Layout: [vel, pos, landmark - pos (x3), other - pos (x2), comm zeros (x2)]
    np.testing.assert_allclose(o[0, 2:], [0, 0, 0, 0, 0.2, 0, 3, 1, 0.2, 0, 3, 0, 0, 0, 0, 0], atol=1e-6)
    np.testing.assert_allclose(o[2, 8:14], [0, 1, -3, 0, -2.8, 0], atol=1e-6)
    np.testing.assert_array_equal(obs["state"][1], o.reshape(-1))


def test_spaces_match_adapter_layout() -> None:
    from sb3_qmix.envs.adapter import ParallelEnvAdapter

    for N in (1, 3, 5):
        venv = VecSimpleSpread(n_envs=2, N=N)
        obs_dim = 6 * N
        expected = spaces.Dict(
            {
                "obs": spaces.Box(-np.inf, np.inf, (N, obs_dim), np.float32),
                "state": spaces.Box(-np.inf, np.inf, (N * obs_dim,), np.float32),
                "action_mask": spaces.MultiBinary((N, 5)),
            }
        )
        assert venv.observation_space == expected
        assert venv.action_space == spaces.MultiDiscrete([5] * N)
        ref = _mpe2_env(N)
        assert ref.observation_space(ref.possible_agents[0]).shape == (obs_dim,)
        assert ref.state_space.shape == (N * obs_dim,)
        adapter = ParallelEnvAdapter(ref)
        assert venv.observation_space == adapter.observation_space
        assert venv.action_space == adapter.action_space
        assert venv.entity_layout == adapter.entity_layout
        obs = venv.reset()
        assert venv.observation_space.contains({k: v[0] for k, v in obs.items()})
        assert obs["action_mask"].dtype == np.int8 and obs["action_mask"].all()
        assert obs["obs"].shape == (2, N, obs_dim) and obs["state"].shape == (2, N * obs_dim)


def test_drop_in_for_adapter_dummy_vec_env() -> None:
    from sb3_qmix.envs.adapter import ParallelEnvAdapter

    N, n_envs, max_cycles = 3, 2, 6
    dummy = DummyVecEnv([lambda: ParallelEnvAdapter(_mpe2_env(N, max_cycles=max_cycles)) for _ in range(n_envs)])
    venv = VecSimpleSpread(n_envs=n_envs, N=N, max_cycles=max_cycles)
    dummy.seed(11)
    venv.seed(11)
    d_obs, v_obs = dummy.reset(), venv.reset()
    rng = np.random.default_rng(1)
    for _ in range(2 * max_cycles):
        for key in ("obs", "state", "action_mask"):
            np.testing.assert_allclose(v_obs[key], d_obs[key], rtol=0, atol=ATOL)  # type: ignore[call-overload]
        actions = rng.integers(0, 5, (n_envs, N))
        d_obs, d_rew, d_done, d_info = dummy.step(actions)
        v_obs, v_rew, v_done, v_info = venv.step(actions)
        np.testing.assert_allclose(v_rew, d_rew, rtol=0, atol=ATOL)
        np.testing.assert_array_equal(v_done, d_done)
        for d, v in zip(d_info, v_info, strict=True):
            assert v["TimeLimit.truncated"] == d["TimeLimit.truncated"]
            if "terminal_observation" in d:
                # Only "state": the adapter blanks agents that truncated in its final "obs"/"action_mask",
                # VecSimpleSpread keeps mpe2's real last observation (checked in the step-by-step test).
                np.testing.assert_allclose(
                    v["terminal_observation"]["state"], d["terminal_observation"]["state"], rtol=0, atol=ATOL
                )
    assert d_done.all()


def test_auto_reset_and_terminal_observation() -> None:
    n_envs, N, max_cycles = 4, 3, 5
    venv = VecSimpleSpread(n_envs=n_envs, N=N, max_cycles=max_cycles, seed=3)
    twin = VecSimpleSpread(n_envs=n_envs, N=N, max_cycles=max_cycles + 1, seed=3)  # does not reset at step 5
    venv.reset()
    twin.reset()
    actions = np.random.default_rng(0).integers(0, 5, (max_cycles, n_envs, N))
    for t in range(max_cycles - 1):
        obs, rew, done, info = venv.step(actions[t])
        twin.step(actions[t])
        assert rew.dtype == np.float32 and rew.shape == (n_envs,)
        assert done.dtype == np.bool_ and not done.any()
        assert all(i == {"TimeLimit.truncated": False} for i in info)
    obs, rew, done, info = venv.step(actions[-1])
    twin_obs, twin_rew, twin_done, _ = twin.step(actions[-1])
    assert done.all() and not twin_done.any()
    np.testing.assert_array_equal(rew, twin_rew)
    for e in range(n_envs):
        assert info[e]["TimeLimit.truncated"] is True
        terminal = info[e]["terminal_observation"]
        assert set(terminal) == {"obs", "state", "action_mask"}
        for key in terminal:
            assert terminal[key].shape == venv.observation_space[key].shape  # type: ignore[index]
            np.testing.assert_array_equal(terminal[key], twin_obs[key][e])
    # The returned observation starts a new episode: zero velocities, new positions.
    assert np.all(obs["obs"][:, :, 0:2] == 0)
    assert not np.allclose(obs["obs"], twin_obs["obs"])
    assert all(venv.get_state(e)["steps"] == 0 for e in range(n_envs))
    np.testing.assert_array_equal(obs["state"], obs["obs"].reshape(n_envs, -1))
    # Returned batches are fresh arrays, not views of internal buffers.
    snapshot = {k: v.copy() for k, v in obs.items()}
    venv.step(actions[0])
    for key in obs:
        np.testing.assert_array_equal(obs[key], snapshot[key])


def test_seeding_is_deterministic() -> None:
    actions = np.random.default_rng(0).integers(0, 5, (60, 3, 3))

    def rollout(venv: VecSimpleSpread) -> list[np.ndarray]:
        out = [venv.reset()["obs"]]
        for a in actions:
            out.append(venv.step(a)[0]["obs"])
        return out

    a = VecSimpleSpread(n_envs=3, seed=5)
    b = VecSimpleSpread(n_envs=3)
    assert b.seed(5) == [5, 6, 7]
    for x, y in zip(rollout(a), rollout(b), strict=True):  # crosses two auto-resets
        np.testing.assert_array_equal(x, y)
    first = VecSimpleSpread(n_envs=3, seed=5).reset()["obs"]
    assert not np.allclose(VecSimpleSpread(n_envs=3, seed=6).reset()["obs"], first)
    assert not np.allclose(first[0], first[1])  # each world has its own stream
    c = VecSimpleSpread(n_envs=3, seed=5)
    c.reset()
    assert not np.allclose(c.reset()["obs"], first)  # seeds are used once, then the stream continues
    c.seed(5)
    np.testing.assert_array_equal(c.reset()["obs"], first)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"n_envs": 0}, "n_envs"),
        ({"n_envs": 2.0}, "n_envs"),
        ({"N": 0}, "N "),
        ({"N": True}, "N "),
        ({"local_ratio": 1.5}, "local_ratio"),
        ({"local_ratio": -0.1}, "local_ratio"),
        ({"local_ratio": "0.5"}, "local_ratio"),
        ({"max_cycles": 0}, "max_cycles"),
        ({"reward_aggregation": "max"}, "reward_aggregation"),
        ({"seed": -1}, "seed"),
        ({"seed": 1.5}, "seed"),
    ],
)
def test_bad_arguments_raise(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match) as excinfo:
        VecSimpleSpread(**kwargs)
    assert "Fix:" in str(excinfo.value)


def test_bad_actions_raise() -> None:
    venv = VecSimpleSpread(n_envs=2, N=3, seed=0)
    venv.reset()
    with pytest.raises(ValueError, match="n_envs x N"):
        venv.step(np.zeros((2, 2), dtype=np.int64))
    with pytest.raises(ValueError, match=r"\[0, 5\)"):
        venv.step(np.full((2, 3), 5))
    with pytest.raises(ValueError, match=r"\[0, 5\)"):
        venv.step(np.full((2, 3), -1))
    with pytest.raises(ValueError, match="integers"):
        venv.step(np.full((2, 3), 0.5))
    with pytest.raises(ValueError, match="shape"):
        venv.set_state(0, np.zeros((2, 2)), np.zeros((3, 2)), np.zeros((3, 2)))
    obs, _, _, _ = venv.step(np.ones((2, 3), dtype=np.float32))  # integral floats are accepted
    assert obs["obs"].shape == (2, 3, 18)


def test_vec_env_api_and_vec_monitor() -> None:
    venv = VecSimpleSpread(n_envs=3, N=2, max_cycles=4, seed=0)
    assert venv.get_attr("render_mode") == [None, None, None]
    assert venv.get_attr("N", indices=[0, 2]) == [2, 2]
    assert venv.get_attr("possible_agents", indices=1) == [["agent_0", "agent_1"]]
    assert venv.has_attr("max_cycles") and not venv.has_attr("no_such_attribute")
    venv.set_attr("local_ratio", 0.0)
    assert venv.local_ratio == 0.0
    with pytest.raises(ValueError, match="indices=None"):
        venv.set_attr("local_ratio", 1.0, indices=[0])
    assert venv.env_method("get_state", 1, indices=[0, 1])[0]["agent_pos"].shape == (2, 2)
    assert venv.env_is_wrapped(gym.wrappers.TimeLimit) == [False, False, False]
    with pytest.raises(NotImplementedError):
        venv.get_images()

    monitored = VecMonitor(venv)
    monitored.reset()
    total = np.zeros(3)
    for _ in range(4):
        _, rew, done, info = monitored.step(np.zeros((3, 2), dtype=np.int64))
        total += rew
    assert done.all()
    np.testing.assert_allclose([i["episode"]["r"] for i in info], total, rtol=1e-5)
    assert [i["episode"]["l"] for i in info] == [4, 4, 4]
    monitored.close()
