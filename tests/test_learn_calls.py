"""Several learn() calls on one model: no episode goes on across an env reset, hidden states restart with it."""

from __future__ import annotations

import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback

from sb3_qmix import QMIX
from sb3_qmix.envs import make_ma_vec_env

FAST = dict(learning_starts=30, train_freq=5, batch_size=4, buffer_size=1_000, policy_kwargs=dict(hidden_dim=16))
EPISODE = 10  # steps per episode of spread()
MAX_STEP = 0.5  # an agent moves at most ~0.2 per simple_spread step; a reset puts it anywhere in [-1, 1]^2


def spread(seed: int = 0):
    return make_ma_vec_env("simple_spread_v3", n_envs=1, seed=seed, env_kwargs=dict(N=2, max_cycles=EPISODE))


def stored_lengths(model: QMIX) -> list[int]:
    buf = model.replay_buffer
    return buf.lengths[np.flatnonzero(buf.complete)].tolist()


def largest_jump(model: QMIX) -> float:
    """Largest one-step move of an agent's own position (obs[2:4]) inside any stored episode."""
    buf = model.replay_buffer
    jumps = [0.0]
    for slot in np.flatnonzero(buf.complete):
        pos = buf.obs[slot, : buf.lengths[slot] + 1, :, 2:4]  # (T+1, N, 2)
        jumps.append(float(np.linalg.norm(np.diff(pos, axis=0), axis=-1).max()))
    return max(jumps)


class StopAt(BaseCallback):
    def __init__(self, step: int) -> None:
        super().__init__()
        self.step = step

    def _on_step(self) -> bool:
        return self.num_timesteps < self.step


class HiddenAtStart(BaseCallback):
    def _on_training_start(self) -> None:
        self.hidden = self.model._hidden.clone()

    def _on_step(self) -> bool:
        return True


def test_a_new_learn_call_closes_the_open_episode_instead_of_continuing_it():
    model = QMIX("MlpPolicy", spread(), seed=0, **FAST)
    model.learn(35)  # 3 episodes and 5 steps of a fourth
    model.learn(10)  # SB3 resets the env: a new episode starts
    assert sorted(stored_lengths(model)) == [5, 10, 10, 10, 10]
    assert largest_jump(model) < MAX_STEP, "an episode holds steps of two episodes"


def test_learn_with_reset_num_timesteps_false_continues_the_episode():
    model = QMIX("MlpPolicy", spread(), seed=0, **FAST)
    model.learn(35)
    model.learn(5, reset_num_timesteps=False)  # same env, not reset: the fourth episode goes on
    assert sorted(stored_lengths(model)) == [10, 10, 10, 10]
    assert largest_jump(model) < MAX_STEP


def test_a_callback_stop_ends_the_episodes_and_the_next_learn_resets_the_env():
    model = QMIX("MlpPolicy", spread(), seed=0, **FAST)
    model.learn(100, callback=StopAt(13))  # steps 11 and 12 stored; step 13 taken but never stored
    assert model.num_timesteps == 13 and model._last_obs is None
    model.learn(10, reset_num_timesteps=False)
    assert sorted(stored_lengths(model)) == [2, 10, 10]
    assert largest_jump(model) < MAX_STEP


def test_hidden_state_restarts_when_set_env_brings_a_new_env():
    model = QMIX("RnnPolicy", spread(), seed=0, **FAST)
    model.learn(15)
    assert model._hidden.abs().sum() > 0, "mid-episode: the agents carry a hidden state"
    model.set_env(spread(seed=5))
    start = HiddenAtStart()
    model.learn(10, callback=start, reset_num_timesteps=False)
    assert th.count_nonzero(start.hidden) == 0, "a reset env starts from a zero hidden state"
    assert sorted(stored_lengths(model)) == [5, 10, 10]
