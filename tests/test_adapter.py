"""ParallelEnvAdapter and make_ma_vec_env: spaces, padding, masks, episode ends, errors."""

from __future__ import annotations

import sys

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test
from stable_baselines3.common.env_checker import check_env
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv
from toy_envs import ContinuousEnv, HeteroEnv

from sb3_qmix.envs import ParallelEnvAdapter, TwoStepGame, make_ma_vec_env
from sb3_qmix.envs.adapter import NO_OP
from sb3_qmix.envs.make import env_factory
from sb3_qmix.envs.mpe2_versions import mpe2_module

simple_spread = mpe2_module("simple_spread")  # the installed mpe2 line's simple_spread (v3 in mpe2 1.1, v4 in 1.2)


def test_check_env_passes_on_simple_spread_and_two_step():
    check_env(ParallelEnvAdapter(simple_spread.parallel_env(N=3)), warn=False)
    check_env(ParallelEnvAdapter(TwoStepGame()), warn=False)
    check_env(ParallelEnvAdapter(HeteroEnv()), warn=False)


def test_two_step_game_passes_pettingzoo_parallel_api_test():
    parallel_api_test(TwoStepGame(), num_cycles=10)


def test_simple_spread_spaces_and_state_match_mpe2():
    raw = simple_spread.parallel_env(N=3, max_cycles=25)
    adapter = ParallelEnvAdapter(raw)
    assert adapter.observation_space["obs"].shape == (3, 18)
    assert adapter.observation_space["state"].shape == (54,)
    assert adapter.observation_space["action_mask"].shape == (3, 5)
    assert list(adapter.action_space.nvec) == [5, 5, 5]
    obs, _ = adapter.reset(seed=3)
    # The adapter rebuilds mpe2's state from the observations: it must equal env.state().
    np.testing.assert_array_equal(obs["state"], raw.state())
    for _ in range(5):
        obs, *_ = adapter.step(adapter.action_space.sample())
        np.testing.assert_array_equal(obs["state"], raw.state())
    assert adapter.max_episode_length == 25


def test_team_reward_is_sum_or_mean_of_agent_rewards():
    for aggregation, expected in [("sum", 11.0), ("mean", 5.5)]:
        adapter = ParallelEnvAdapter(HeteroEnv(), reward_aggregation=aggregation)
        adapter.reset()
        _, reward, *_ = adapter.step(np.array([0, 0]))
        assert reward == pytest.approx(expected)


def test_heterogeneous_agents_are_padded_and_masked():
    env = HeteroEnv()
    adapter = ParallelEnvAdapter(env)
    assert adapter.observation_space["obs"].shape == (2, 5)
    assert list(adapter.action_space.nvec) == [4, 4]
    obs, _ = adapter.reset()
    np.testing.assert_array_equal(obs["action_mask"], [[1, 1, 0, 0], [1, 1, 1, 1]])
    np.testing.assert_allclose(obs["obs"][0], [0.1, 0.1, 0.1, 0, 0])  # padded with zeros
    np.testing.assert_allclose(obs["obs"][1], [0.1] * 5)


def test_agent_leaving_early_is_masked_and_excluded_from_reward():
    env = HeteroEnv(a_steps=2, limit=4)
    adapter = ParallelEnvAdapter(env)
    adapter.reset()
    _, r1, term, trunc, _ = adapter.step(np.array([1, 3]))
    assert r1 == 11.0 and not term and not trunc
    obs, r2, term, trunc, _ = adapter.step(np.array([1, 3]))  # `a` terminates here
    assert r2 == 11.0 and not term and not trunc
    np.testing.assert_array_equal(obs["action_mask"][0], [1, 0, 0, 0])  # only the no-op left
    obs, r3, term, trunc, _ = adapter.step(np.array([NO_OP, 2]))
    assert r3 == 10.0, "a departed agent must not share the team reward"
    assert "a" not in env.last_actions, "a departed agent's action must not reach the env"
    np.testing.assert_array_equal(obs["obs"][0], 0.0)
    _, _, term, trunc, _ = adapter.step(np.array([NO_OP, 2]))
    assert trunc and not term, "the episode ended on b's time limit: a truncation"


def test_time_limit_is_truncation_and_keeps_last_observation():
    adapter = ParallelEnvAdapter(simple_spread.parallel_env(N=2, max_cycles=3))
    adapter.reset(seed=0)
    for _t in range(3):
        obs, _, term, trunc, _ = adapter.step(np.array([1, 2]))
    assert trunc and not term
    # Bootstrapping through the cut needs the real final observation and action mask.
    assert np.abs(obs["obs"]).sum() > 0
    assert obs["action_mask"].all()


def test_termination_when_all_agents_terminate():
    adapter = ParallelEnvAdapter(TwoStepGame())
    adapter.reset()
    adapter.step(np.array([1, 0]))
    _, reward, term, trunc, _ = adapter.step(np.array([1, 1]))
    assert reward == 8.0 and term and not trunc


def test_bad_inputs_raise_clear_errors():
    with pytest.raises(TypeError, match="AEC"):
        ParallelEnvAdapter(simple_spread.env())
    with pytest.raises(ValueError, match="Discrete"):
        ParallelEnvAdapter(simple_spread.parallel_env(continuous_actions=True))
    with pytest.raises(ValueError, match="Discrete"):
        ParallelEnvAdapter(ContinuousEnv())
    with pytest.raises(ValueError, match="Unknown env 'simple_sprad_v3'"):
        make_ma_vec_env("simple_sprad_v3")
    with pytest.raises(ValueError, match="Cannot import"):
        make_ma_vec_env("no_such_module:factory")
    with pytest.raises(ValueError, match="reward_aggregation"):
        ParallelEnvAdapter(TwoStepGame(), reward_aggregation="max")
    adapter = ParallelEnvAdapter(HeteroEnv(changing_agents=True))
    adapter.reset()
    with pytest.raises(ValueError, match="same agent set"):
        adapter.reset()


def test_missing_mpe2_is_named_with_the_fix(monkeypatch):
    """Without an importable mpe2, an mpe2 name says so, not "Unknown env 'x'. Did you mean 'x'?"."""
    monkeypatch.setitem(sys.modules, "mpe2", None)  # makes `import mpe2` raise ImportError
    with pytest.raises(ImportError, match=r"mpe2 cannot be imported .*pip install mpe2"):
        env_factory("simple_spread_v3")
    with pytest.raises(ValueError, match="Unknown env 'no_such_name'"):
        env_factory("no_such_name")  # not mpe2-shaped: the usual message


def test_make_ma_vec_env_by_name_path_and_callable():
    by_name = make_ma_vec_env("simple_spread_v3", n_envs=2, seed=0, env_kwargs=dict(N=2))
    assert isinstance(by_name, DummyVecEnv) and by_name.num_envs == 2
    assert by_name.observation_space["obs"].shape == (2, 12)
    by_path = make_ma_vec_env("toy_envs:hetero_env")
    assert by_path.observation_space["obs"].shape == (2, 5)
    by_callable = make_ma_vec_env(TwoStepGame, n_envs=3)
    obs = by_callable.reset()
    assert obs["obs"].shape == (3, 2, 3)


def test_make_ma_vec_env_seeding_is_reproducible():
    first = make_ma_vec_env("simple_spread_v3", n_envs=2, seed=7).reset()
    second = make_ma_vec_env("simple_spread_v3", n_envs=2, seed=7).reset()
    other = make_ma_vec_env("simple_spread_v3", n_envs=2, seed=8).reset()
    np.testing.assert_array_equal(first["obs"], second["obs"])
    assert not np.allclose(first["obs"], other["obs"])
    assert not np.allclose(first["obs"][0], first["obs"][1]), "each env slot gets its own seed"


def test_subproc_vec_env_steps_whole_teams():
    vec = make_ma_vec_env("simple_spread_v3", n_envs=2, seed=0, vec_env_cls=SubprocVecEnv)
    try:
        obs = vec.reset()
        obs, rewards, dones, infos = vec.step(np.zeros((2, 3), dtype=np.int64))
        assert obs["obs"].shape == (2, 3, 18) and rewards.shape == (2,)
        assert infos[0]["agent_rewards"].shape == (3,)
        assert rewards[0] == pytest.approx(infos[0]["agent_rewards"].sum())
    finally:
        vec.close()
