"""QMIX in SB3 conventions: construction, predict, save/load, callbacks, multi-env, logging, errors."""

from __future__ import annotations

import os

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.callbacks import CheckpointCallback, EvalCallback
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.utils import LinearSchedule
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecMonitor
from toy_envs import EarlyEndEnv, HeteroEnv

from sb3_qmix import QMIX
from sb3_qmix.envs import ParallelEnvAdapter, TwoStepGame, VecSimpleSpread, make_ma_vec_env
from sb3_qmix.envs.mpe2_versions import mpe2_module
from sb3_qmix.qmix.mixers import QMixer

simple_spread = mpe2_module("simple_spread")  # the installed mpe2 line's (v3 in mpe2 1.1, v4 in 1.2)

TINY = dict(hidden_dim=16)
FAST = dict(learning_starts=50, batch_size=4, buffer_size=1_000, target_update_interval=50, policy_kwargs=TINY)


def spread(n_envs: int = 1, seed: int = 0, **kwargs):
    return make_ma_vec_env("simple_spread_v3", n_envs=n_envs, seed=seed, env_kwargs=dict(N=2, max_cycles=10), **kwargs)


@pytest.mark.parametrize("policy", ["MlpPolicy", "RnnPolicy", "AttnPolicy"])
def test_learn_runs_and_logs_on_simple_spread(policy, tmp_path):
    model = QMIX(policy, spread(), tensorboard_log=str(tmp_path), seed=0, **FAST)
    model.learn(300, progress_bar=True)
    values = model.logger.name_to_value
    assert model.num_timesteps == 300
    for key in ("train/loss", "train/q_taken_mean", "train/td_error_abs"):
        assert key in values and np.isfinite(values[key])
    assert 0.0 < model.exploration_rate < 1.0
    # rollout/ep_rew_mean comes from SB3's Monitor: the team return of whole episodes.
    assert len(model.ep_info_buffer) == 30 and all(info["l"] == 10 for info in model.ep_info_buffer)
    assert any(f.startswith("QMIX_") for f in os.listdir(tmp_path)), "TensorBoard run folder written"


def test_accepts_name_parallel_env_adapter_and_vec_env():
    for env in (simple_spread.parallel_env(N=2), ParallelEnvAdapter(TwoStepGame()), spread(), "two_step_v0"):
        model = QMIX("MlpPolicy", env, **FAST)
        assert model.n_envs == 1
    model = QMIX("AttnPolicy", "simple_spread_v3", seed=0, **FAST)
    assert isinstance(model.get_env(), VecMonitor) and isinstance(model.get_env().venv, VecSimpleSpread)
    assert model.n_envs == 8, "a simple_spread name gets the vectorized env with 8 worlds"
    assert model.policy.agent_net.layout[0] == ("self", 1, 4), "simple_spread's entity layout is used"
    model = QMIX("MlpPolicy", "simple_spread_v3", vectorized=False, **FAST)
    assert isinstance(model.get_env(), DummyVecEnv) and model.n_envs == 1


def test_rejects_bad_inputs():
    from gymnasium.envs.classic_control import CartPoleEnv

    with pytest.raises((TypeError, AssertionError), match="MultiDiscrete|Dict"):
        QMIX("MlpPolicy", CartPoleEnv())
    with pytest.raises(TypeError, match="AEC"):
        QMIX("MlpPolicy", simple_spread.env())
    with pytest.raises(ValueError, match="Unknown mixer"):
        QMIX("MlpPolicy", spread(), mixer="qtran")
    with pytest.raises(ValueError, match="Unknown policy"):
        QMIX("CnnPolicy", spread())


def test_predict_shapes_dict_and_pettingzoo_inputs():
    model = QMIX("MlpPolicy", spread(n_envs=2), **FAST)
    obs = model.get_env().reset()
    actions, state = model.predict(obs, deterministic=True)
    assert actions.shape == (2, 2) and state is None
    single, _ = model.predict({k: v[0] for k, v in obs.items()}, deterministic=True)
    np.testing.assert_array_equal(single, actions[0])
    raw = simple_spread.parallel_env(N=2, max_cycles=10)
    agent_obs, _ = raw.reset(seed=0)
    agent_actions, _ = model.predict(agent_obs, deterministic=True)
    assert set(agent_actions) == set(raw.agents) and all(0 <= a < 5 for a in agent_actions.values())
    raw.step(agent_actions)


def test_predict_respects_action_masks():
    model = QMIX("MlpPolicy", ParallelEnvAdapter(HeteroEnv()), **FAST)
    obs = model.get_env().reset()
    for deterministic in (True, False):
        model.exploration_rate = 1.0
        for _ in range(50):
            actions, _ = model.predict(obs, deterministic=deterministic)
            assert actions[0, 0] in (0, 1), "agent a has only 2 real actions"


def test_recurrent_predict_carries_and_resets_hidden_state():
    model = QMIX("RnnPolicy", spread(), **FAST)
    obs = model.get_env().reset()
    _, h1 = model.predict(obs, deterministic=True)
    assert h1.shape == (1, 2, 16) and np.abs(h1).sum() > 0
    _, h2 = model.predict(obs, state=h1, deterministic=True)
    assert not np.allclose(h1, h2), "the hidden state is carried"
    _, h_reset = model.predict(obs, state=h2, episode_start=np.array([True]), deterministic=True)
    np.testing.assert_allclose(h_reset, h1, atol=1e-6, err_msg="episode_start zeroes the hidden state")
    lstm = QMIX("RnnPolicy", spread(), policy_kwargs=dict(hidden_dim=16, rnn_type="lstm"), learning_starts=50)
    _, h = lstm.predict(obs)
    assert h.shape == (1, 2, 32), "LSTM carries [h | c]"


@pytest.mark.parametrize("policy", ["MlpPolicy", "RnnPolicy", "AttnPolicy"])
def test_save_load_round_trip_gives_identical_predictions(policy, tmp_path):
    model = QMIX(policy, spread(), seed=1, **FAST)
    model.learn(200)
    obs = model.get_env().reset()
    before, _ = model.predict(obs, deterministic=True)
    with th.no_grad():
        q_before = model.policy.agent_net(th.as_tensor(obs["obs"]))[0]
    model.save(tmp_path / "model.zip")
    loaded = QMIX.load(tmp_path / "model.zip", env=spread())
    after, _ = loaded.predict(obs, deterministic=True)
    np.testing.assert_array_equal(before, after)
    with th.no_grad():
        np.testing.assert_allclose(loaded.policy.agent_net(th.as_tensor(obs["obs"]))[0], q_before)
    loaded.learn(100, reset_num_timesteps=False)  # training goes on after loading

    params = model.get_parameters()
    fresh = QMIX(policy, spread(), seed=2, **FAST)
    fresh.set_parameters(params)
    np.testing.assert_array_equal(fresh.predict(obs, deterministic=True)[0], before)


def test_loading_into_env_with_other_agent_count_raises(tmp_path):
    model = QMIX("MlpPolicy", spread(), **FAST)
    model.save(tmp_path / "m.zip")
    other = make_ma_vec_env("simple_spread_v3", env_kwargs=dict(N=3, max_cycles=10))
    with pytest.raises(ValueError, match="agent count"):
        QMIX.load(tmp_path / "m.zip", env=other)


def test_replay_buffer_save_load(tmp_path):
    model = QMIX("MlpPolicy", spread(), **FAST)
    model.learn(100)
    size = model.replay_buffer.size()
    assert size == 100
    model.save_replay_buffer(tmp_path / "buffer.pkl")
    model2 = QMIX("MlpPolicy", spread(), **FAST)
    model2.load_replay_buffer(tmp_path / "buffer.pkl")
    assert model2.replay_buffer.size() == size
    np.testing.assert_array_equal(model2.replay_buffer.actions, model.replay_buffer.actions)


def test_learning_rate_schedule_drives_every_optimizer_and_survives_save_load(tmp_path):
    schedule = LinearSchedule(1e-3, 1e-5, end_fraction=1.0)  # the fast preset's kind of schedule
    model = QMIX("MlpPolicy", spread(), learning_rate=schedule, ensemble_size=2, seed=0, **FAST)
    model.learn(400)
    expected = schedule(model._current_progress_remaining)  # the last update's value
    assert expected < 1e-4  # near the end of the run: well below the start
    for optimizer in (model.policy.optimizer, model.ensemble.optimizer):
        assert [group["lr"] for group in optimizer.param_groups] == pytest.approx([expected] * len(optimizer.param_groups))
    model.save(tmp_path / "model.zip")
    loaded = QMIX.load(tmp_path / "model.zip", env=spread())
    assert loaded.lr_schedule(1.0) == pytest.approx(1e-3) and loaded.lr_schedule(0.0) == pytest.approx(1e-5)


def test_same_seed_same_run():
    def run(seed):
        model = QMIX("RnnPolicy", spread(seed=seed), seed=seed, **FAST)
        model.learn(300)
        buf = model.replay_buffer
        return buf.actions.sum(), buf.rewards.sum()

    assert run(3) == run(3)
    assert run(3) != run(4)


def test_eval_and_checkpoint_callbacks_work_and_eval_stays_out_of_buffer(tmp_path):
    model = QMIX("MlpPolicy", spread(), **FAST)
    eval_cb = EvalCallback(spread(seed=99), n_eval_episodes=3, eval_freq=100, log_path=str(tmp_path), verbose=0)
    ckpt_cb = CheckpointCallback(save_freq=150, save_path=str(tmp_path / "ckpt"), name_prefix="qmix")
    model.learn(300, callback=[eval_cb, ckpt_cb])
    assert len(eval_cb.evaluations_results) == 3
    assert sorted(os.listdir(tmp_path / "ckpt")) == ["qmix_150_steps.zip", "qmix_300_steps.zip"]
    assert model.replay_buffer.size() == 300, "evaluation episodes must not enter the replay buffer"


@pytest.mark.parametrize("vec_env_cls", [None, SubprocVecEnv])
def test_multi_env_training(vec_env_cls):
    env = spread(n_envs=4, vec_env_cls=vec_env_cls)
    try:
        model = QMIX("RnnPolicy", env, **FAST)
        model.learn(400)
        assert model.num_timesteps == 400
        assert model.replay_buffer.n_complete() == 40  # 10-step episodes
        assert model.replay_buffer.lengths[model.replay_buffer.complete].tolist() == [10] * 40
        # Episodic train_freq becomes vector steps; one update per stored episode, as with one env.
        assert model.train_freq.frequency == 10 and model.gradient_steps == 1
        assert model._n_updates == 36, "4 episodes a 10-step rollout, from the second (learning_starts=50)"
        mean_return, _ = evaluate_policy(model, env, n_eval_episodes=4)
        assert np.isfinite(mean_return)
    finally:
        env.close()


@pytest.mark.parametrize("train_freq, per_update", [((1, "episode"), 1), ((2, "episode"), 2)])
def test_updates_follow_stored_episodes_whatever_n_envs_where_episodes_end_early(train_freq, per_update):
    # Episodes of 3, 5 and 10 steps under a 12-step limit: one env trains once per (n) episodes,
    # and so must several, though SB3 steps them in rounds of the episode limit.
    for n_envs in (1, 4):
        env = make_ma_vec_env(lambda: EarlyEndEnv(), n_envs=n_envs, seed=0)
        model = QMIX("MlpPolicy", env, train_freq=train_freq, learning_starts=0, seed=0,
                     batch_size=4, buffer_size=2_000, policy_kwargs=TINY)  # fmt: skip
        assert model.max_episode_length == 12
        model.learn(480)
        stored = model.replay_buffer.n_sequences_stored
        assert stored == model.replay_buffer.n_complete() >= 70, "480 steps of 6-step episodes"
        assert model._n_updates == stored // per_update, f"n_envs={n_envs}: one update per {per_update} episode(s)"


def test_heterogeneous_env_trains_with_masks():
    model = QMIX("MlpPolicy", ParallelEnvAdapter(HeteroEnv(a_steps=2, limit=4)), **FAST)
    model.learn(200)
    buf = model.replay_buffer
    done_slots = np.flatnonzero(buf.complete)
    # After agent `a` terminates (step 2) its stored actions are the no-op only.
    assert (buf.actions[done_slots, 2:4, 0] == 0).all()
    assert (buf.actions[done_slots, :2, 0] <= 1).all(), "padded actions never taken"
    assert (buf.terminated[done_slots, 3] == 0).all(), "b's time limit is not a termination"


def test_mixer_is_monotonic_in_agent_utilities():
    mixer = QMixer(n_agents=3, state_dim=6)
    qs = th.randn(64, 3, requires_grad=True)
    mixer(qs, th.randn(64, 6)).sum().backward()
    assert (qs.grad >= 0).all()


def test_attention_does_not_mix_minibatch_rows():
    # The paper's code ran attention across the minibatch axis; rows must be independent.
    model = QMIX("AttnPolicy", spread(), **FAST)
    net = model.policy.agent_net
    obs = th.randn(8, 2, 12)
    with th.no_grad():
        full, _ = net(obs)
        single, _ = net(obs[3:4])
        permuted, _ = net(obs.flip(0))
    th.testing.assert_close(full[3:4], single)
    th.testing.assert_close(full.flip(0), permuted)


def test_recurrent_sequences_do_not_mix_minibatch_rows():
    model = QMIX("RnnPolicy", spread(), **FAST)
    obs = th.randn(5, 7, 2, 12)  # (B, T, N, obs_dim)
    with th.no_grad():
        full = model.policy.agent_net.forward_sequence(obs)
        one = model.policy.agent_net.forward_sequence(obs[2:3])
    th.testing.assert_close(full[2:3], one)


def test_td_lambda_targets_match_hand_computation():
    model = QMIX("MlpPolicy", "two_step_v0", td_lambda=0.5, gamma=0.9)
    rewards = th.tensor([[1.0, 2.0, 3.0], [1.0, 0.0, 0.0]])
    terminated = th.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, 0.0]])
    filled = th.tensor([[1.0, 1.0, 1.0], [1.0, 0.0, 0.0]])
    q_next = th.tensor([[10.0, 20.0, 30.0], [5.0, 7.0, 7.0]])
    targets = model._td_targets(rewards, terminated, filled, q_next)
    # Row 0: G2 = 3 (terminal); G1 = 2 + .9 * (.5 * 20 + .5 * 3); G0 = 1 + .9 * (.5 * 10 + .5 * G1).
    g1 = 2 + 0.9 * (0.5 * 20 + 0.5 * 3)
    th.testing.assert_close(targets[0], th.tensor([1 + 0.9 * (0.5 * 10 + 0.5 * g1), g1, 3.0]))
    # Row 1 ends after one step (a time-limit cut): it bootstraps from Q_next alone.
    assert targets[1, 0].item() == pytest.approx(1 + 0.9 * 5)
    one_step = QMIX("MlpPolicy", "two_step_v0", gamma=0.9, td_lambda=0.0)._td_targets(rewards, terminated, filled, q_next)
    th.testing.assert_close(one_step, rewards + 0.9 * (1 - terminated) * q_next)
    with pytest.raises(ValueError, match="td_lambda"):
        QMIX("MlpPolicy", "two_step_v0", td_lambda=1.5)


def test_truncated_episodes_bootstrap_and_terminated_do_not():
    model = QMIX("MlpPolicy", spread(), **FAST)
    model.learn(100)
    buf = model.replay_buffer
    done = np.flatnonzero(buf.complete)
    assert (buf.terminated[done] == 0).all(), "simple_spread only hits time limits: never terminal"
    two_step = QMIX("MlpPolicy", "two_step_v0", learning_starts=10)
    two_step.learn(20)
    slots = np.flatnonzero(two_step.replay_buffer.complete)
    np.testing.assert_array_equal(two_step.replay_buffer.terminated[slots, 1], 1.0)
