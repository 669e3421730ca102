"""QMIX arguments and inputs that must either work or fail with a clear error (SB3 conventions)."""

from __future__ import annotations

import warnings
from types import SimpleNamespace

import numpy as np
import pytest
import torch as th

from sb3_qmix import QMIX
from sb3_qmix.envs import ParallelEnvAdapter, make_ma_vec_env, make_parallel_env
from sb3_qmix.envs.cooperation import competitive_reason
from sb3_qmix.envs.mpe2_versions import SIMPLE_SPREAD_NAMES, mpe2_module
from sb3_qmix.qmix.mixers import VDNMixer

FAST = dict(learning_starts=20, batch_size=4, buffer_size=1_000, policy_kwargs=dict(hidden_dim=16))


def spread(n_envs: int = 1, n_agents: int = 2, seed: int = 0):
    return make_ma_vec_env("simple_spread_v3", n_envs=n_envs, seed=seed, env_kwargs=dict(N=n_agents, max_cycles=10))


def test_max_grad_norm_none_trains_without_clipping():
    model = QMIX("MlpPolicy", spread(), max_grad_norm=None, ensemble_size=2, seed=0, **FAST)
    model.learn(60)  # the main update and the ensemble's both ran
    assert model._n_updates > 0 and np.isfinite(model.logger.name_to_value["train/ensemble_loss"])
    with pytest.raises(ValueError, match="max_grad_norm must be > 0 or None"):
        QMIX("MlpPolicy", spread(), max_grad_norm=0.0)


def test_env_settings_without_an_env_name_are_refused():
    with pytest.raises(ValueError, match="only apply when env is a name"):
        QMIX("MlpPolicy", spread(), n_envs=4)


def test_load_by_name_applies_n_envs_and_env_kwargs(tmp_path):
    model = QMIX("MlpPolicy", "simple_spread_v3", env_kwargs=dict(N=2, max_cycles=10), n_envs=2, **FAST)
    model.save(tmp_path / "m.zip")
    loaded = QMIX.load(tmp_path / "m.zip", env="simple_spread_v3", n_envs=4, env_kwargs=dict(N=2, max_cycles=10))
    assert loaded.n_envs == 4 and loaded.get_env().num_envs == 4
    loaded.learn(80)  # the buffer is sized for the 4 envs
    assert loaded.replay_buffer.n_complete() == 8
    with pytest.raises(ValueError, match="only apply when env is a name"):
        QMIX.load(tmp_path / "m.zip", env=spread(), n_envs=4)
    with pytest.raises(ValueError, match="only apply when env is a name"):
        QMIX.load(tmp_path / "m.zip", env_kwargs=dict(N=2))


@pytest.mark.parametrize("policy", ["MlpPolicy", "RnnPolicy"])
def test_predict_with_another_agent_count_names_both_shapes(policy):
    model = QMIX(policy, spread(n_agents=2), **FAST)
    obs3 = spread(n_envs=2, n_agents=3).reset()
    with pytest.raises(ValueError, match=r"shape \(2, 3, 18\); this model expects \(2, 12\)"):
        model.predict(obs3)
    with pytest.raises(ValueError, match=r"shape \(3, 18\); this model expects \(2, 12\)"):
        model.predict({k: v[0] for k, v in obs3.items()})


def test_policy_predict_carries_the_recurrent_state_like_qmix_predict():
    model = QMIX("RnnPolicy", spread(n_envs=2), seed=0, **FAST)
    model.learn(60)
    env = model.get_env()
    obs = env.reset()
    state_model = state_policy = None
    starts = np.ones(2, dtype=bool)
    for _ in range(12):  # across an episode end
        a_model, state_model = model.predict(obs, state_model, starts, deterministic=True)
        a_policy, state_policy = model.policy.predict(obs, state_policy, starts)
        np.testing.assert_array_equal(a_policy, a_model)
        np.testing.assert_allclose(state_policy, state_model, atol=1e-6)
        obs, _, starts, _ = env.step(a_model)
    one, one_state = model.policy.predict({k: v[0] for k, v in obs.items()}, state_policy[0])
    assert one.shape == (2,) and one_state.shape == state_policy.shape[1:]
    assert th.count_nonzero(th.as_tensor(state_policy)) > 0


def test_mixer_kind_replaces_the_mixer_string_and_old_saves_load(tmp_path):
    model = QMIX("MlpPolicy", spread(), mixer="vdn", **FAST)
    assert model.mixer_kind == "vdn" and isinstance(model.policy.mixer, VDNMixer)
    with pytest.warns(DeprecationWarning, match="mixer_kind"):
        assert model.mixer == "vdn"
    # A model saved before the rename stored the string as `mixer`.
    del model.__dict__["mixer_kind"]
    model.__dict__["mixer"] = "vdn"
    model.save(tmp_path / "old.zip")
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)
        loaded = QMIX.load(tmp_path / "old.zip", env=spread())
    assert loaded.mixer_kind == "vdn" and isinstance(loaded.policy.mixer, VDNMixer) and "mixer" not in loaded.__dict__


@pytest.mark.parametrize("name", ["simple_tag_v3", "simple_adversary_v3"])
def test_competitive_envs_warn_with_the_reason(name):
    with pytest.warns(UserWarning, match=rf"{name[:-3]}_v\d is competitive: .*team reward"):
        ParallelEnvAdapter(make_parallel_env(name))


def test_adversary_agent_names_are_a_sign_and_cooperative_envs_do_not_warn():
    hunt = SimpleNamespace(metadata={"name": "hunt_v0"}, possible_agents=["adversary_0", "agent_0", "agent_1"])
    assert "hunt_v0 has adversary agents (adversary_0)" in competitive_reason(hunt)
    assert competitive_reason(SimpleNamespace(metadata={}, possible_agents=["adversary_0", "adversary_1"])) is None
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for name in ("simple_spread_v3", "simple_reference_v3", "simple_speaker_listener_v4"):
            ParallelEnvAdapter(make_parallel_env(name))


@pytest.mark.parametrize("name", SIMPLE_SPREAD_NAMES)
def test_both_simple_spread_names_build_the_installed_mpe2_env(name):
    installed = mpe2_module("simple_spread").__name__.split(".")[-1]
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # v3 / v4 are the same env here: no warning
        env = make_parallel_env(name, dict(N=2))
        model = QMIX("AttnPolicy", name, n_envs=2, **FAST)
    assert env.metadata["name"] == installed
    assert model.get_env().num_envs == 2, "the vectorized port for either name"
    assert model.policy.agent_net.layout[0] == ("self", 1, 4), "simple_spread's entity layout for either name"


def test_a_pettingzoo_dict_of_another_team_size_is_refused():
    model = QMIX("MlpPolicy", spread(n_agents=3), **FAST)
    smaller = mpe2_module("simple_spread").parallel_env(N=2)
    obs, _ = smaller.reset(seed=0)  # agent_0 and agent_1 exist in both teams, with 12 entries instead of 18
    with pytest.raises(ValueError, match="agent_0's observation has 12 entries; this model was trained on 18"):
        model.predict(obs)
    same = mpe2_module("simple_spread").parallel_env(N=3)
    actions, _ = model.predict(same.reset(seed=0)[0])
    assert sorted(actions) == ["agent_0", "agent_1", "agent_2"]


def test_set_env_with_another_team_names_the_agents():
    model = QMIX("MlpPolicy", "simple_spread_v3", env_kwargs=dict(N=3), **FAST)
    four = make_ma_vec_env("simple_spread_v3", n_envs=8, env_kwargs=dict(N=4), vectorized=True)
    with pytest.raises(ValueError, match=r"not this model's \(3 agents of 18 observations"):
        model.set_env(four)
    model.set_env(make_ma_vec_env("simple_spread_v3", n_envs=8, env_kwargs=dict(N=3), vectorized=True))


def test_a_model_built_by_name_records_its_env_through_save_and_load(tmp_path):
    model = QMIX("MlpPolicy", "simple_spread_v3", env_kwargs=dict(N=2, max_cycles=10), **FAST)
    model.save(tmp_path / "m.zip")
    loaded = QMIX.load(tmp_path / "m.zip")
    assert (loaded.env_name, loaded.env_kwargs) == ("simple_spread_v3", {"N": 2, "max_cycles": 10})
    assert QMIX("MlpPolicy", spread(), **FAST).env_name is None, "a built env has no name to record"


def test_learn_stops_at_its_budget_with_several_envs():
    model = QMIX("MlpPolicy", "simple_spread_v3", n_envs=8, env_kwargs=dict(N=2, max_cycles=10), **FAST)
    model.learn(1_004)  # train_freq is 10 vector steps (80 env steps): SB3 alone would collect 1,040
    assert 1_004 <= model.num_timesteps < 1_004 + 8
