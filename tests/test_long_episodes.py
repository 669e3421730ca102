"""Long episodes (RWARE's 500 steps): windows of sequence_length steps, updates that follow env steps, burn-in."""

from __future__ import annotations

import numpy as np
import pytest

from sb3_qmix import QMIX

RWARE = "rware:rware-tiny-2ag-v2"
pytest.importorskip("rware")
FAST = dict(batch_size=4, buffer_size=4_000, policy_kwargs=dict(hidden_dim=16))


def test_long_episodes_are_learnt_from_windows_with_one_update_per_window():
    model = QMIX("MlpPolicy", RWARE, n_envs=4, learning_starts=0, seed=0, **FAST)
    assert model.max_episode_length == 500 and model.sequence_length == 100, "the default window: at most 100 steps"
    assert model.env.__class__.__name__ == "VecMonitor", "QMIX builds the batched port (VecRware) from the name"
    model.learn(2_000)
    assert model._n_updates == 2_000 // 100, "one update per window's worth of env steps, whatever n_envs"
    buffer = model.replay_buffer
    assert buffer.max_episode_length == 100 and buffer.n_complete() == 2_000 // 100
    assert (buffer.lengths[buffer.complete] == 100).all() and buffer.terminated.sum() == 0, "time-limit windows bootstrap"
    whole = QMIX("MlpPolicy", RWARE, n_envs=4, learning_starts=0, seed=0, sequence_length=500, **FAST)
    whole.learn(2_000)
    assert whole._n_updates == 4 * 2_000 // (4 * 500), "whole episodes: five times fewer updates"


def test_recurrent_agents_burn_in_on_the_previous_window():
    model = QMIX("RnnPolicy", RWARE, n_envs=2, sequence_length=40, learning_starts=0, seed=0, **FAST)
    assert model.burn_in == 10, "a quarter of the window by default, for recurrent agents"
    model.learn(400)
    buffer = model.replay_buffer
    continued = np.flatnonzero(buffer.complete & (buffer.burn > 0))
    assert continued.size and (buffer.burn[continued] == 10).all() and (buffer.lengths[continued] == 50).all()
    batch = buffer._get_samples(continued)
    assert batch.filled.sum(dim=1).tolist() == [40.0] * continued.size, "no loss on the burn-in steps"
    assert QMIX("MlpPolicy", RWARE, n_envs=2, sequence_length=40, **FAST).burn_in == 0, "feed-forward: none"
    assert QMIX("RnnPolicy", "simple_spread_v3", **FAST).burn_in == 0, "episodes that fit one window: none"


def test_window_settings_out_of_range_name_the_fix():
    with pytest.raises(ValueError, match="sequence_length must be an integer >= 1"):
        QMIX("MlpPolicy", RWARE, sequence_length=0, **FAST)
    with pytest.raises(ValueError, match=r"burn_in \(50\) must be below sequence_length \(50\)"):
        QMIX("RnnPolicy", RWARE, sequence_length=50, burn_in=50, **FAST)
    with pytest.raises(ValueError, match="burn_in must be an integer >= 0"):
        QMIX("RnnPolicy", RWARE, burn_in=-1, **FAST)
