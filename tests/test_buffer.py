"""EpisodeReplayBuffer: per-env episode writing, terminal observations, time limits, slot reuse."""

from __future__ import annotations

import numpy as np
import pytest
from gymnasium import spaces

from sb3_qmix.common.buffers import EpisodeReplayBuffer

N_AGENTS, OBS_DIM, N_ACTIONS = 2, 3, 4
OBS_SPACE = spaces.Dict(
    {
        "obs": spaces.Box(-np.inf, np.inf, (N_AGENTS, OBS_DIM), np.float32),
        "state": spaces.Box(-np.inf, np.inf, (N_AGENTS * OBS_DIM,), np.float32),
        "action_mask": spaces.MultiBinary((N_AGENTS, N_ACTIONS)),
    }
)
ACT_SPACE = spaces.MultiDiscrete([N_ACTIONS] * N_AGENTS)


def batch(values: list[float]) -> dict[str, np.ndarray]:
    """Observations whose every entry is the given per-env value (so we can trace them)."""
    v = np.asarray(values, dtype=np.float32)
    return {
        "obs": np.broadcast_to(v[:, None, None], (len(v), N_AGENTS, OBS_DIM)).copy(),
        "state": np.broadcast_to(v[:, None], (len(v), N_AGENTS * OBS_DIM)).copy(),
        "action_mask": np.ones((len(v), N_AGENTS, N_ACTIONS), dtype=np.int8),
    }


def test_staggered_episodes_from_two_envs_are_stored_whole():
    buf = EpisodeReplayBuffer(100, OBS_SPACE, ACT_SPACE, device="cpu", n_envs=2, max_episode_length=5)
    # env 0: episode of 2 steps (terminates); env 1: episode of 3 steps (time limit).
    script = [([0, 10], [1, 11], [False, False]), ([1, 11], [2, 12], [True, False]), ([100, 12], [101, 13], [False, True])]
    for step, (o, n, d) in enumerate(script):
        infos = [{}, {"TimeLimit.truncated": bool(d[1])}]
        buf.add(batch(o), batch(n), np.full((2, 2), step), np.array([1.0, 2.0]), np.array(d), infos)
    assert buf.n_complete() == 2 and buf.size() == 5
    first, second = 0, 1  # slots open in order of first write
    np.testing.assert_array_equal(buf.obs[first, :3, 0, 0], [0, 1, 2])  # T+1 observations, terminal one last
    np.testing.assert_array_equal(buf.obs[second, :4, 0, 0], [10, 11, 12, 13])
    np.testing.assert_array_equal(buf.terminated[first, :2], [0, 1])
    np.testing.assert_array_equal(buf.terminated[second, :3], [0, 0, 0]), "a time limit is not terminal"
    sample = buf._get_samples(np.array([first, second]))
    assert sample.obs.shape == (2, 4, N_AGENTS, OBS_DIM)  # cut to the longest episode (3 steps) + 1
    np.testing.assert_array_equal(sample.filled.numpy(), [[1, 1, 0], [1, 1, 1]])
    # env 0's next episode started at step 2 and is not sampleable until it ends.
    assert not buf.complete[2] and buf.obs[2, 0, 0, 0] == 100


def test_end_open_episodes_closes_them_as_cuts_and_restarts_every_env_in_a_fresh_slot():
    buf = EpisodeReplayBuffer(100, OBS_SPACE, ACT_SPACE, device="cpu", n_envs=2, max_episode_length=5)
    buf.add(batch([0, 10]), batch([1, 11]), np.zeros((2, 2)), np.zeros(2), np.array([False, False]), [{}, {}])
    buf.end_open_episodes()  # e.g. learn() or a resumed run reset the envs
    buf.add(batch([50, 60]), batch([51, 61]), np.zeros((2, 2)), np.zeros(2), np.array([True, True]), [{}, {}])
    # The two one-step episodes were closed (as time-limit cuts: not terminal), not continued.
    assert buf.n_complete() == 4 and buf.size() == 4
    np.testing.assert_array_equal(buf.lengths[:4], [1, 1, 1, 1])
    np.testing.assert_array_equal(buf.obs[:2, :2, 0, 0], [[0, 1], [10, 11]])
    np.testing.assert_array_equal(buf.terminated[:2, 0], [0, 0])
    np.testing.assert_array_equal(np.sort(buf.obs[2:4, 0, 0, 0]), [50, 60])  # new slots, starting at step 0
    buf.end_open_episodes()  # nothing open: nothing changes
    assert buf.n_complete() == 4 and buf.size() == 4


def test_optimize_memory_usage_is_accepted_and_warns_that_it_does_nothing():
    with pytest.warns(UserWarning, match="ignores optimize_memory_usage"):
        EpisodeReplayBuffer(100, OBS_SPACE, ACT_SPACE, device="cpu", optimize_memory_usage=True)


def test_long_episode_continues_in_a_new_slot():
    buf = EpisodeReplayBuffer(100, OBS_SPACE, ACT_SPACE, device="cpu", n_envs=1, max_episode_length=2)
    for t in range(5):
        buf.add(batch([t]), batch([t + 1]), np.zeros((1, 2)), np.array([0.0]), np.array([t == 4]), [{}])
    np.testing.assert_array_equal(buf.obs[0, :3, 0, 0], [0, 1, 2])
    np.testing.assert_array_equal(buf.obs[1, :3, 0, 0], [2, 3, 4]), "the chunk starts from the last next_obs"
    np.testing.assert_array_equal(buf.obs[2, :2, 0, 0], [4, 5])
    assert buf.size() == 5 and buf.n_complete() == 3


def test_full_buffer_overwrites_oldest_episode_and_keeps_counts():
    buf = EpisodeReplayBuffer(6, OBS_SPACE, ACT_SPACE, device="cpu", n_envs=1, max_episode_length=2)  # 3 slots
    for episode in range(5):
        for t in range(2):
            buf.add(batch([episode]), batch([episode]), np.zeros((1, 2)), np.array([0.0]), np.array([t == 1]), [{}])
    assert buf.full and buf.n_complete() == 3 and buf.size() == 6
    assert sorted(buf.obs[:, 0, 0, 0].tolist()) == [2.0, 3.0, 4.0]
    sample = buf.sample(8)
    assert set(sample.indices.tolist()) <= {0, 1, 2}


def one_step_episodes(buf: EpisodeReplayBuffer, values: list[float], expert: list[bool]) -> None:
    """One finished 1-step episode per value (one env), flagged as the expert's where asked."""
    for value, flag in zip(values, expert, strict=True):
        buf.pending_expert = np.array([flag])
        buf.add(batch([value]), batch([value + 0.5]), np.zeros((1, 2)), np.zeros(1), np.array([True]), [{}])


def test_expert_share_draws_that_part_of_every_minibatch_from_expert_episodes():
    np.random.seed(0)
    buf = EpisodeReplayBuffer(100, OBS_SPACE, ACT_SPACE, device="cpu", n_envs=1, max_episode_length=1)
    one_step_episodes(buf, list(range(100)), [v == 7 for v in range(100)])  # 1 expert episode in 100
    assert buf.sample(20).expert.sum() <= 2, "uniform by default"
    buf.expert_share = 0.25
    for _ in range(5):
        assert buf.sample(20).expert.sum() >= 5


def test_protected_expert_episodes_survive_the_fifo_up_to_their_share():
    buf = EpisodeReplayBuffer(10, OBS_SPACE, ACT_SPACE, device="cpu", n_envs=1, max_episode_length=1)
    buf.protected_fraction = 0.3
    one_step_episodes(buf, [0, 1, 2, 3, 4, 5, 6, 7, 8, 9], [True, True, False, False, True, True] + [False] * 4)
    one_step_episodes(buf, [10, 11, 12, 13, 14, 15], [False] * 6)  # 6 more episodes into a full buffer
    kept = set(buf.obs[buf.complete, 0, 0, 0].astype(int).tolist())
    # 4 expert episodes exceed the 3 slots they may hold: the oldest goes, the other three stay.
    assert {1, 4, 5} <= kept and 0 not in kept and len(kept) == 10
    unprotected = EpisodeReplayBuffer(10, OBS_SPACE, ACT_SPACE, device="cpu", n_envs=1, max_episode_length=1)
    one_step_episodes(unprotected, list(range(16)), [v in (0, 1, 4, 5) for v in range(16)])
    assert not {0, 1, 4, 5} & set(unprotected.obs[unprotected.complete, 0, 0, 0].astype(int).tolist())
