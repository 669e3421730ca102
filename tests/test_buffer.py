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
    np.testing.assert_array_equal(buf.terminated[second, :3], [0, 0, 0], err_msg="a time limit is not terminal")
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
    np.testing.assert_array_equal(buf.obs[1, :3, 0, 0], [2, 3, 4], err_msg="the chunk starts from the last next_obs")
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


def test_expert_batch_share_draws_that_part_of_every_minibatch_from_expert_episodes():
    np.random.seed(0)
    buf = EpisodeReplayBuffer(100, OBS_SPACE, ACT_SPACE, device="cpu", n_envs=1, max_episode_length=1)
    one_step_episodes(buf, list(range(100)), [v == 7 for v in range(100)])  # 1 expert episode in 100
    assert buf.sample(20).expert.sum() <= 2, "uniform by default"
    buf.expert_batch_share = 0.25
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


# ---------------------------------------------------------------------- demonstrations (DQfD)
def play_episode(buf: EpisodeReplayBuffer, mark: float, length: int, expert_rate: float, rng) -> None:
    """One finished episode of one env whose observations all carry ``mark``; each step is the
    expert's with probability ``expert_rate`` (1: an expert-played episode)."""
    for t in range(length):
        buf.pending_expert = np.array([rng.random() < expert_rate])
        done = np.array([t == length - 1])
        buf.add(batch([mark]), batch([mark]), np.zeros((1, 2)), np.zeros(1), done, [{}])


def demo_share(buf: EpisodeReplayBuffer, is_demo_mark, n_batches: int = 200, batch_size: int = 32) -> float:
    """Share of the sampled transitions (filled steps) that come from demonstrations."""
    demo_steps = all_steps = 0.0
    for _ in range(n_batches):
        sample = buf.sample(batch_size)
        marks = sample.obs[:, 0, 0, 0].numpy()
        steps = sample.filled.sum(dim=1).numpy()
        demo_steps += steps[is_demo_mark(marks)].sum()
        all_steps += steps.sum()
    return demo_steps / all_steps


def test_gated_episodes_through_a_wrapping_buffer_leave_the_demonstrations_protected_and_sampled():
    # 100 slots: 40 expert-played warm-up episodes, then 300 of the learner's with 20% gated expert
    # steps. Nearly every gated episode holds an expert step (0.8**25 = 0.004 have none): counted as
    # demonstrations they took every slot and left none of the warm-up's (issue 19).
    rng = np.random.default_rng(0)
    np.random.seed(0)
    buf = EpisodeReplayBuffer(2_500, OBS_SPACE, ACT_SPACE, device="cpu", n_envs=1, max_episode_length=25)
    buf.protected_fraction, buf.expert_batch_share = 0.25, 0.25
    for i in range(40):
        play_episode(buf, -1.0 - i, 25, 1.0, rng)
    for i in range(300):
        play_episode(buf, float(i), 25, 0.2, rng)
    marks = buf.obs[buf.complete, 0, 0, 0]
    assert buf.n_complete() == 100
    assert (marks < 0).sum() == 25, "the warm-up's demonstrations fill their protected quarter"
    assert buf.n_demos() == 25 and (buf.obs[buf.is_demo(), 0, 0, 0] < 0).all(), "gated episodes are no demonstrations"
    assert buf.expert[buf.complete & ~buf.is_demo()].mean() == pytest.approx(0.2, abs=0.03), "their expert steps stay"
    share = demo_share(buf, lambda m: m < 0)
    assert share == pytest.approx(0.25, abs=0.02), share
    buf.expert_batch_share = 0.0
    assert demo_share(buf, lambda m: m < 0) == pytest.approx(0.25, abs=0.03), "uniform: the demonstrations' own share"


def test_demonstration_share_is_a_share_of_transitions_when_demonstrations_are_shorter():
    rng = np.random.default_rng(1)
    np.random.seed(1)
    buf = EpisodeReplayBuffer(5_000, OBS_SPACE, ACT_SPACE, device="cpu", n_envs=1, max_episode_length=25)
    buf.expert_batch_share = 0.4
    for i in range(30):
        play_episode(buf, -1.0 - i, 8, 1.0, rng)  # the expert finishes in 8 steps
        play_episode(buf, float(i), 25, 0.0, rng)
    assert demo_share(buf, lambda m: m < 0) == pytest.approx(0.4, abs=0.03)


def test_demo_threshold_decides_which_episodes_are_demonstrations():
    rng = np.random.default_rng(2)
    buf = EpisodeReplayBuffer(1_000, OBS_SPACE, ACT_SPACE, device="cpu", n_envs=1, max_episode_length=10)
    for rate, mark in ((0.0, 0.0), (0.3, 1.0), (0.6, 2.0), (1.0, 3.0)):
        buf.pending_expert = None
        for t in range(10):  # exactly round(rate * 10) expert steps
            buf.pending_expert = np.array([t < round(rate * 10)])
            buf.add(batch([mark]), batch([mark]), np.zeros((1, 2)), np.zeros(1), np.array([t == 9]), [{}])
    demos = lambda: sorted(buf.obs[buf.is_demo(), 0, 0, 0].tolist())  # noqa: E731
    assert demos() == [2.0, 3.0]  # the default threshold is half of the steps
    buf.set_demo_threshold(0.3)
    assert demos() == [1.0, 2.0, 3.0]
    buf.set_demo_threshold(1.0)
    assert demos() == [3.0]
    for bad in (0.0, 1.5, -0.1):
        with pytest.raises(ValueError, match="demo_threshold must be in"):
            buf.set_demo_threshold(bad)
    del rng


def test_reset_envs_drop_stale_expert_flags_and_advice_labels():
    buf = EpisodeReplayBuffer(100, OBS_SPACE, ACT_SPACE, device="cpu", n_envs=1, max_episode_length=5)
    buf.add(batch([0]), batch([1]), np.zeros((1, 2)), np.zeros(1), np.array([False]), [{}])
    # The expert chose (or advised) a step, then the envs were reset before it was stored.
    buf.pending_expert, buf.pending_labels = np.array([True]), np.full((1, 2), 3)
    buf.end_open_episodes()
    buf.add(batch([5]), batch([6]), np.zeros((1, 2)), np.zeros(1), np.array([True]), [{}])
    slot = int(np.flatnonzero(buf.obs[:, 0, 0, 0] == 5)[0])
    assert buf.expert[slot, 0] == 0 and (buf.labels[slot, 0] == -1).all()


# ---------------------------------------------------------------------- windows of long episodes
def test_long_episode_is_stored_as_windows_with_a_burn_in_that_carries_no_loss():
    buf = EpisodeReplayBuffer(1_000, OBS_SPACE, ACT_SPACE, device="cpu", n_envs=1, max_episode_length=10, burn_in=3)
    for t in range(25):  # one 25-step episode: windows of 10, 10 and 5 learnt steps
        buf.add(batch([t]), batch([t + 1]), np.full((1, 2), t % 4), np.array([float(t)]), np.array([t == 24]), [{}])
    assert buf.n_complete() == 3 and buf.size() == 25, "burn-in steps are not counted as transitions"
    first, second, third = 0, 1, 2
    assert buf.lengths[[first, second, third]].tolist() == [10, 13, 8]
    assert buf.burn[[first, second, third]].tolist() == [0, 3, 3]
    assert buf.obs[second, :14, 0, 0].tolist() == list(range(7, 21)), "steps 7-9 replayed, then 10-19 and next obs 20"
    assert buf.rewards[third, :8].tolist() == list(range(17, 25))
    assert buf.terminated[third, 7] == 1.0 and buf.terminated[second].sum() == 0
    sample = buf._get_samples(np.array([first, second, third]))
    assert sample.filled.sum(dim=1).tolist() == [10.0, 10.0, 5.0]
    assert sample.filled[1, :3].sum() == 0 and sample.filled[1, 3:13].all()
    with pytest.raises(ValueError, match="burn_in must be an integer in"):
        EpisodeReplayBuffer(100, OBS_SPACE, ACT_SPACE, device="cpu", max_episode_length=10, burn_in=10)
