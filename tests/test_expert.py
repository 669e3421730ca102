"""Uncertainty ensemble, expert hook and ExpertExplorationCallback."""

from __future__ import annotations

import json
import time
import warnings

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.callbacks import CallbackList, CheckpointCallback, EvalCallback
from stable_baselines3.common.logger import configure
from toy_envs import HeteroEnv

from sb3_qmix import QMIX, ExpertExplorationCallback
from sb3_qmix.envs import ParallelEnvAdapter, make_ma_vec_env
from sb3_qmix.planners import HungarianPlanner, get_task
from sb3_qmix.qmix.ensemble import MixerEnsemble, StackedQMixer
from sb3_qmix.qmix.returns import lambda_returns

FAST = dict(learning_starts=50, batch_size=4, buffer_size=1_000, target_update_interval=50, policy_kwargs=dict(hidden_dim=16))


def spread(n_envs: int = 2, seed: int = 0):
    return make_ma_vec_env("simple_spread_v3", n_envs=n_envs, seed=seed, env_kwargs=dict(N=2, max_cycles=10), vectorized=True)


def qmix(ensemble_size: int = 3, n_envs: int = 2, seed: int = 0, env=None, **kwargs) -> QMIX:
    return QMIX("MlpPolicy", env or spread(n_envs, seed), ensemble_size=ensemble_size, seed=seed, **{**FAST, **kwargs})


class ConstPlanner:
    """Always the same joint action; counts calls and the envs it was asked about."""

    def __init__(self, action: int = 0) -> None:
        self.action, self.calls, self.envs_asked = action, 0, 0

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        self.calls += 1
        self.envs_asked += len(observation["obs"])
        return np.full(observation["obs"].shape[:2], self.action, dtype=np.int64), state


def attached(model: QMIX, callback: ExpertExplorationCallback) -> ExpertExplorationCallback:
    """Install the callback on the model as learn() would, to drive its hook directly."""
    model.set_logger(configure(None, []))
    callback.init_callback(model)
    callback.on_training_start({}, {})
    return callback


def drive(model: QMIX, uncertainty: np.ndarray) -> np.ndarray:
    """One acting step through the installed hook; :return: the expert flags."""
    obs = model.env.reset() if model._last_obs is None else model._last_obs
    model._last_obs = obs
    actions = np.ones((model.n_envs, 2), dtype=np.int64)
    executed, used = model.expert_hook(obs, actions, np.asarray(uncertainty, dtype=np.float32))
    assert executed.shape == actions.shape
    return used


# ---------------------------------------------------------------------- ensemble
def test_stacked_mixer_equals_independent_monotonic_qmixers():
    stacked = StackedQMixer(3, n_agents=2, state_dim=12)
    qs, state = th.randn(4, 5, 2, requires_grad=True), th.randn(4, 5, 12)
    out = stacked(qs, state)  # (K, 4, 5)
    for k in range(3):
        th.testing.assert_close(out[k], stacked.member(k)(qs, state))
    per_member_qs, per_member_state = th.randn(3, 4, 5, 2), th.randn(3, 4, 5, 12)
    out2 = stacked.forward_members(per_member_qs, per_member_state)
    for k in range(3):
        th.testing.assert_close(out2[k], stacked.member(k)(per_member_qs[k], per_member_state[k]))
    out.sum().backward()
    assert (qs.grad >= 0).all(), "every member is monotonic in the agent utilities"
    assert not th.allclose(out[0], out[1]), "members start from different weights"


def test_uncertainty_is_zero_without_ensemble_and_positive_with_one(tmp_path):
    single = qmix(ensemble_size=1)
    single.learn(100)
    assert single.ensemble is None
    np.testing.assert_array_equal(single.last_uncertainty, np.zeros(2))
    obs = single.get_env().reset()
    np.testing.assert_array_equal(single.predict_uncertainty(obs), np.zeros(2))

    model = qmix(ensemble_size=3)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    before = model.ensemble.members.flat.detach().clone()
    model.learn(200, log_interval=1)
    assert model.last_uncertainty.shape == (2,) and (model.last_uncertainty > 0).all()
    assert (model.predict_uncertainty(obs) > 0).all()
    after = model.ensemble.members.flat.detach()
    assert ((after - before).abs().sum(dim=1) > 0).all(), "every member was trained"
    members = [model.ensemble.members.member(k) for k in range(3)]
    qs, state = th.randn(16, 2), th.as_tensor(np.repeat(obs["state"][:1], 16, axis=0))
    with th.no_grad():
        values = th.stack([m(qs, state) for m in members])
    assert (values.std(dim=0) > 1e-4).all(), "trained members still disagree"
    header = (tmp_path / "progress.csv").read_text().splitlines()[0].split(",")
    assert "expert/uncertainty_mean" in header and "train/ensemble_loss" in header


def test_bootstrap_weights_are_poisson_per_episode_and_mask_members():
    model = qmix(ensemble_size=3)
    model.learn(400)
    buf = model.replay_buffer
    weights = buf.bootstrap[buf.complete]  # (episodes, K)
    assert weights.shape[1] == 3 and len(weights) == 40
    assert (weights == np.round(weights)).all() and (weights >= 0).all()
    assert 0.7 < weights.mean() < 1.3 and (weights == 0).any(), "Poisson(1): mean 1, some episodes left out"
    assert model.replay_buffer.sample(4).bootstrap.shape == (4, 3)

    ensemble = MixerEnsemble(3, n_agents=2, state_dim=12, batch_size=5)
    only_second = th.zeros(4, 3)
    only_second[2] = 1.0
    idx = ensemble.sample_episodes(only_second)
    assert idx.shape == (3, 5) and (idx == 2).all(), "a member trains only on episodes its bootstrap drew"

    # A member whose weights are all zero gets no update; the others do.
    ensemble = MixerEnsemble(3, n_agents=2, state_dim=12, lr=1e-2)
    before = ensemble.members.flat.detach().clone()
    q, states, filled = th.randn(3, 4, 5, 2), th.randn(3, 4, 6, 12), th.ones(3, 4, 5)
    weights = th.ones(3, 4)
    weights[1] = 0.0
    ensemble.train_step(q, q, states, filled, lambda q_next: th.ones_like(q_next), weights, max_grad_norm=10.0)
    moved = (ensemble.members.flat.detach() - before).abs().sum(dim=1)
    assert moved[1] == 0 and moved[0] > 0 and moved[2] > 0


def test_bad_ensemble_size_is_rejected():
    with pytest.raises(ValueError, match="ensemble_size"):
        qmix(ensemble_size=0)


# ---------------------------------------------------------------------- the hook in QMIX
def test_expert_hook_flags_reach_the_replay_buffer():
    model = qmix(ensemble_size=1)
    seen = []

    def hook(obs, actions, uncertainty):
        seen.append((obs["obs"].shape, actions.shape, uncertainty.shape))
        actions = actions.copy()
        actions[0] = 0  # env 0 always does what the "expert" says: no-op
        return actions, np.array([True, False])

    model.expert_hook = hook
    model.learn(100)
    assert seen[0] == ((2, 2, 12), (2, 2), (2,))
    buf = model.replay_buffer
    flagged = buf.expert[: buf.n_episodes, : buf.max_episode_length] == 1.0
    assert flagged.sum() == 50, "one flag per vector step, env 0 only"
    assert (buf.actions[flagged] == 0).all(), "the hook's actions are executed and stored"
    filled = np.arange(buf.max_episode_length)[None] < buf.lengths[:, None]
    assert (buf.actions[~flagged & filled] != 0).any(), "env 1 kept its own actions"

    model.expert_hook = lambda obs, actions, uncertainty: (actions[:1], np.ones(1, bool))
    with pytest.raises(ValueError, match="expert_hook returned"):
        model.learn(10)


def test_no_hook_stores_no_expert_flags():
    model = qmix(ensemble_size=1)
    model.learn(100)
    assert model.replay_buffer.expert.sum() == 0 and model.replay_buffer.pending_expert is None


# ---------------------------------------------------------------------- threshold and budget
@pytest.mark.parametrize("scale", [0.01, 300.0])
def test_adaptive_threshold_hits_the_target_rate_on_any_q_scale(scale):
    # The paper's code compared the std to an absolute 1 while Q values were in the hundreds, so it
    # asked the expert at every step. The adaptive default is scale-free and follows drifting values.
    rng = np.random.default_rng(0)
    model = qmix(ensemble_size=2, n_envs=8)
    cb = attached(
        model, ExpertExplorationCallback(ConstPlanner(), target_query_rate=0.1, warmup_steps=0, max_query_fraction=1.0)
    )
    flags = []
    for step in range(1_500):
        drift = np.exp(step / 500)  # uncertainties grow ~20x, as they do while the ensemble trains
        flags.append(drive(model, scale * drift * rng.lognormal(0.0, 0.5, size=8)))
    rate = np.mean(flags[500:])
    assert 0.08 < rate < 0.13, rate
    assert cb.threshold > 10 * scale, "the threshold followed the uncertainties up"

    absolute = attached(
        qmix(ensemble_size=2, n_envs=8),
        ExpertExplorationCallback(ConstPlanner(), uncertainty_threshold=1.0, warmup_steps=0, max_query_fraction=1.0),
    )
    rate_abs = np.mean([drive(absolute.model, scale * rng.lognormal(0.0, 0.5, size=8)) for _ in range(200)])
    assert (rate_abs > 0.95) if scale > 1 else (rate_abs < 0.05), "an absolute threshold depends on the Q scale"


def test_adaptive_threshold_in_training_gives_about_the_target_rate():
    model = qmix(ensemble_size=3, n_envs=4, learning_starts=100, buffer_size=2_000)  # holds every step
    cb = ExpertExplorationCallback(HungarianPlanner(), target_query_rate=0.1, max_query_fraction=1.0, warmup_steps=100)
    model.learn(1_600, callback=cb)
    rate_after_warmup = cb.n_gated_queries / (cb.n_steps - 100)
    assert 0.06 < rate_after_warmup < 0.15, rate_after_warmup
    assert cb.n_warmup_queries == 100, "the expert plays the warm-up by default"
    assert cb.n_failures == 0 and cb.n_expert_steps == cb.n_queries == model.replay_buffer.expert.sum()


def test_state_dict_carries_counters_and_the_adaptive_threshold_over():
    rng = np.random.default_rng(0)
    kwargs = dict(target_query_rate=0.1, warmup_steps=0, max_query_fraction=1.0)
    first = attached(qmix(ensemble_size=2, n_envs=8), ExpertExplorationCallback(ConstPlanner(), **kwargs))
    for _ in range(300):
        drive(first.model, 5.0 * rng.lognormal(0.0, 0.5, size=8))
    state = json.loads(json.dumps(first.state_dict()))  # what a checkpoint writes and reads
    resumed = attached(qmix(ensemble_size=2, n_envs=8, seed=1), ExpertExplorationCallback(ConstPlanner(), **kwargs))
    resumed.load_state_dict(state)
    assert (resumed.n_steps, resumed.n_queries) == (first.n_steps, first.n_queries) and first.n_queries > 0
    assert resumed.gate.current() == pytest.approx(first.gate.current())
    fresh = attached(qmix(ensemble_size=2, n_envs=8, seed=1), ExpertExplorationCallback(ConstPlanner(), **kwargs))
    assert fresh.gate.current() == np.inf, "without the state a resumed run starts its threshold again"
    # the resumed one asks the expert at the target rate from its first step on
    flags = [drive(resumed.model, 5.0 * rng.lognormal(0.0, 0.5, size=8)) for _ in range(100)]
    assert 0.05 < np.mean(flags) < 0.2


def gate_selectivity(n_envs: int, env_steps: int = 24_000, p: float = 0.2, seed: int = 0) -> tuple[float, float]:
    """Drive the adaptive gate on a known i.i.d. uncertainty stream whose scale drifts up 3x.

    :return: the query rate and the share of the gate's picks that fall in the stream's true top ``p``.
    """
    rng = np.random.default_rng(seed)
    model = qmix(ensemble_size=2, n_envs=n_envs, seed=seed)
    attached(model, ExpertExplorationCallback(ConstPlanner(), target_query_rate=p, warmup_steps=0, max_query_fraction=1.0))
    top = np.exp(0.8416)  # the 1 - p quantile of lognormal(0, 1) at p = 0.2
    steps = env_steps // n_envs
    picks = hits = 0
    for step in range(steps):
        scale = np.exp(1.1 * step / steps)
        u = scale * rng.lognormal(0.0, 1.0, size=n_envs)
        used = drive(model, u)
        picks += used.sum()
        hits += (used & (u > top * scale)).sum()
    return picks / (steps * n_envs), hits / max(picks, 1)


def test_gate_selectivity_does_not_depend_on_the_number_of_envs():
    # The threshold's step once grew with n_envs (a sum over envs): at 64 envs it then jumped so far
    # per vector step that the gate's picks fell towards a random 20% (issue 20).
    rate_1, selectivity_1 = gate_selectivity(1)
    assert rate_1 == pytest.approx(0.2, abs=0.03) and selectivity_1 > 0.8
    for n_envs in (8, 64):
        rate, selectivity = gate_selectivity(n_envs)
        assert rate == pytest.approx(0.2, abs=0.03), (n_envs, rate)
        assert selectivity >= selectivity_1 - 0.03, (n_envs, selectivity, selectivity_1)


def test_a_plan_cut_by_max_queries_does_not_resume_later():
    model = qmix(ensemble_size=2, n_envs=1)
    cb = attached(
        model,
        ExpertExplorationCallback(
            ConstPlanner(), uncertainty_threshold=0.5, max_query_fraction=1.0, warmup_steps=0, plan_horizon=5, max_queries=2
        ),
    )
    assert drive(model, np.ones(1)).all() and drive(model, np.zeros(1)).all()  # a plan of 5: steps 1 and 2
    assert not drive(model, np.zeros(1)).any() and cb._plan_left[0] == 0, "the budget ends the plan"
    cb.budget.max_queries = 10  # (a budget raised later, e.g. by a resumed run with a larger cap)
    assert not drive(model, np.zeros(1)).any(), "the cut plan does not come back"


def test_max_query_fraction_is_a_hard_budget():
    model = qmix(ensemble_size=2, n_envs=8)
    cb = attached(
        model, ExpertExplorationCallback(ConstPlanner(), uncertainty_threshold=0.0, max_query_fraction=0.2, warmup_steps=0)
    )
    for _ in range(100):
        used = drive(model, np.linspace(1, 2, 8))
        assert cb.n_queries <= 0.2 * cb.n_steps
    assert cb.n_queries >= 0.2 * cb.n_steps - 8, "the budget is used, not just respected"
    assert used.sum() <= 2


def test_warmup_and_query_schedule_stop_queries():
    model = qmix(ensemble_size=2, n_envs=4)
    cb = attached(
        model,
        ExpertExplorationCallback(
            ConstPlanner(), uncertainty_threshold=0.0, max_query_fraction=1.0, warmup_steps=10**9, warmup_expert_fraction=0.0
        ),
    )
    assert not any(drive(model, np.ones(4)).any() for _ in range(20)), "no gated queries during warm-up"
    model = qmix(ensemble_size=2, n_envs=4)
    cb = attached(
        model,
        ExpertExplorationCallback(
            ConstPlanner(),
            uncertainty_threshold=0.0,
            max_query_fraction=1.0,
            warmup_steps=0,
            query_schedule=lambda progress: 0.0,
        ),
    )
    assert not any(drive(model, np.ones(4)).any() for _ in range(20)) and cb.n_queries == 0


# ---------------------------------------------------------------------- plans
def test_plan_horizon_keeps_an_env_with_the_expert_and_ends_with_the_episode():
    model = qmix(ensemble_size=2, n_envs=2)
    planner = ConstPlanner()
    cb = attached(
        model,
        ExpertExplorationCallback(planner, uncertainty_threshold=1.0, max_query_fraction=1.0, warmup_steps=0, plan_horizon=4),
    )
    high_once = [np.array([5.0, 0.0])] + [np.zeros(2)] * 5
    flags = np.array([drive(model, u) for u in high_once])
    np.testing.assert_array_equal(flags[:, 0], [1, 1, 1, 1, 0, 0], err_msg="4 steps from one threshold crossing")
    assert not flags[:, 1].any() and cb.n_plans == 1 and cb.n_queries == 4

    drive(model, np.array([5.0, 0.0]))  # a new plan...
    cb.update_locals({"dones": np.array([True, False])})
    cb.on_step()  # ...whose episode ends
    assert not drive(model, np.zeros(2)).any(), "plans do not outlive their episode"


def test_gated_budget_is_a_rate_from_the_end_of_warmup_not_banked_during_it():
    # Measured before the fix: 0.278 of the steps after warm-up went to the expert against a cap of 0.25,
    # because the budget counted the warm-up's steps too and was spent in a burst when it ended.
    model = qmix(ensemble_size=2, n_envs=8)
    cb = attached(
        model,
        ExpertExplorationCallback(
            ConstPlanner(), uncertainty_threshold=0.0, max_query_fraction=0.25, warmup_steps=400, warmup_expert_fraction=0.0
        ),
    )
    for _ in range(50):  # warm-up: 400 env steps, no queries
        drive(model, np.ones(8))
        model.num_timesteps += 8
    assert cb.n_queries == 0
    steps_at_end = cb.n_steps
    flags = []
    for _ in range(40):
        flags.append(drive(model, np.ones(8)))
        model.num_timesteps += 8
        assert cb.n_gated_queries <= 0.25 * (cb.n_steps - steps_at_end), "no burst right after warm-up"
    assert np.mean(flags[:1]) <= 0.25 and np.mean(flags) == pytest.approx(0.25, abs=0.03)


def test_n_plans_counts_only_started_plans():
    model = qmix(ensemble_size=2, n_envs=2)
    cb = attached(
        model, ExpertExplorationCallback(RaisingPlanner(), uncertainty_threshold=1.0, max_query_fraction=1.0, warmup_steps=0)
    )
    with pytest.warns(RuntimeWarning):
        drive(model, np.array([5.0, 0.0]))
    assert cb.n_queries == 1 and cb.n_failures == 1 and cb.n_plans == 0
    ok = attached(
        qmix(ensemble_size=2, n_envs=2),
        ExpertExplorationCallback(ConstPlanner(), uncertainty_threshold=1.0, warmup_steps=0, max_query_fraction=1.0),
    )
    drive(ok.model, np.array([5.0, 5.0]))
    assert ok.n_plans == 2


def test_warmup_episodes_are_played_by_the_expert_in_the_given_fraction():
    model = qmix(ensemble_size=2, n_envs=8, learning_starts=10**9)
    cb = attached(model, ExpertExplorationCallback(ConstPlanner(), warmup_expert_fraction=1.0))
    assert all(drive(model, np.zeros(8)).all() for _ in range(5)), "every warm-up step of every env"
    assert cb.n_warmup_queries == 40 and cb.n_gated_queries == 0
    half = attached(
        qmix(ensemble_size=2, n_envs=64, learning_starts=10**9),
        ExpertExplorationCallback(ConstPlanner(), warmup_expert_fraction=0.5),
    )
    first = drive(half.model, np.zeros(64))
    assert 16 < first.sum() < 48
    np.testing.assert_array_equal(drive(half.model, np.zeros(64)), first)  # drawn per episode, not per step
    half.update_locals({"dones": np.ones(64, dtype=bool)})
    half.on_step()
    assert not np.array_equal(drive(half.model, np.zeros(64)), first), "a new episode draws again"


def test_jump_start_hands_the_first_steps_to_the_expert_and_shrinks():
    model = qmix(ensemble_size=2, n_envs=256)
    cb = attached(
        model,
        ExpertExplorationCallback(
            ConstPlanner(), warmup_steps=0, jump_start_steps=6, jump_start_fraction=0.5, max_query_fraction=0.0
        ),
    )
    flags = np.array([drive(model, np.zeros(256)) for _ in range(10)])  # (steps, envs)
    prefix = flags.sum(axis=0)
    # each env's expert steps are one prefix of length h ~ U{0..6}
    assert all(flags[:h, e].all() and not flags[h:, e].any() for e, h in enumerate(prefix))
    assert prefix.max() == 6 and prefix.min() == 0 and 2.0 < prefix.mean() < 4.0
    assert cb.n_jump_start_queries == flags.sum() and cb.n_gated_queries == 0
    model._current_progress_remaining = 0.5  # half way: h_max has fallen to 0
    cb.update_locals({"dones": np.ones(256, dtype=bool)})
    cb.on_step()
    assert not drive(model, np.zeros(256)).any()


def test_max_queries_and_max_planner_seconds_cap_every_query():
    model = qmix(ensemble_size=2, n_envs=4)
    cb = attached(
        model,
        ExpertExplorationCallback(
            ConstPlanner(), uncertainty_threshold=0.0, max_query_fraction=1.0, warmup_steps=0, max_queries=10
        ),
    )
    for _ in range(10):
        drive(model, np.ones(4))
    assert cb.n_queries == 10
    planner = SlowPlanner()  # 0.05 s a call
    slow = attached(
        qmix(ensemble_size=2, n_envs=4),
        ExpertExplorationCallback(
            planner, uncertainty_threshold=0.0, max_query_fraction=1.0, warmup_steps=0, max_planner_seconds=0.04
        ),
    )
    for _ in range(10):
        drive(slow.model, np.ones(4))
    assert planner.calls == 1 and slow.n_queries == 4 and slow.planner_seconds >= 0.04


def test_margin_weight_follows_its_schedule_and_is_restored():
    model = qmix(ensemble_size=2, n_envs=2, margin_loss_weight=0.0)
    cb = ExpertExplorationCallback(ConstPlanner(), margin_loss_weight=lambda progress: 2.0 * progress, margin=0.5)
    attached(model, cb)
    assert model.margin_loss_weight == pytest.approx(2.0) and model.margin == 0.5
    model._current_progress_remaining = 0.25
    cb.update_locals({"dones": np.zeros(2, dtype=bool)})
    cb.on_step()
    assert model.margin_loss_weight == pytest.approx(0.5)
    cb.on_training_end()
    assert model.margin_loss_weight == 0.0 and model.margin == 0.8
    decaying = attached(
        qmix(ensemble_size=2, n_envs=2),
        ExpertExplorationCallback(ConstPlanner(), margin_loss_weight=1.0, margin_loss_decay=0.5),
    )
    decaying.model._current_progress_remaining = 0.75  # a quarter through: half of the decay
    decaying.on_step()
    assert decaying.model.margin_loss_weight == pytest.approx(0.5)


# ---------------------------------------------------------------------- failures
class RaisingPlanner:
    def predict(self, observation, **kwargs):
        raise RuntimeError("planner crashed")


class ShapePlanner:
    def predict(self, observation, **kwargs):
        return np.zeros((1, 7), dtype=np.int64), None


class OutOfRangePlanner:
    def predict(self, observation, **kwargs):
        return np.full(observation["obs"].shape[:2], 9), None


class NanPlanner:
    def predict(self, observation, **kwargs):
        return np.full(observation["obs"].shape[:2], np.nan), None


class SlowPlanner(ConstPlanner):
    def predict(self, observation, **kwargs):
        time.sleep(0.05)
        return super().predict(observation)


@pytest.mark.parametrize("planner", [RaisingPlanner(), ShapePlanner(), OutOfRangePlanner(), NanPlanner(), SlowPlanner()])
def test_failing_planner_falls_back_to_the_agents_with_one_warning(planner):
    model = qmix(ensemble_size=2)
    logged: list[float] = []
    model.set_logger(configure(None, []))
    record = model.logger.record
    model.logger.record = lambda key, value, exclude=None: (
        logged.append(value) if key == "expert/failures" else None,
        record(key, value, exclude),
    )
    cb = ExpertExplorationCallback(
        planner, uncertainty_threshold=0.0, max_query_fraction=1.0, warmup_steps=0, planner_timeout=0.01
    )
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        model.learn(120, callback=cb)
    ours = [w for w in caught if "ExpertExplorationCallback" in str(w.message)]
    assert len(ours) == 1, [str(w.message) for w in ours]
    assert model.num_timesteps == 120 and cb.n_failures > 0 and cb.n_failures == cb.n_queries
    assert cb.n_expert_steps == 0 and model.replay_buffer.expert.sum() == 0
    assert logged[-1] == cb.n_failures, "expert/failures is logged"


def test_action_unavailable_under_the_mask_is_a_failure():
    model = qmix(ensemble_size=2, env=ParallelEnvAdapter(HeteroEnv()))
    cb = attached(
        model,
        ExpertExplorationCallback(ConstPlanner(action=3), uncertainty_threshold=0.0, max_query_fraction=1.0, warmup_steps=0),
    )
    obs = model.env.reset()
    model._last_obs = obs
    with pytest.warns(RuntimeWarning, match="not available under its action mask"):
        executed, used = model.expert_hook(obs, np.zeros((1, 2), dtype=np.int64), np.ones(1, np.float32))
    assert not used.any() and (executed == 0).all() and cb.n_failures == 1, "agent a has no action 3"


# ---------------------------------------------------------------------- callback life cycle
def test_callback_in_a_callback_list_with_eval_and_checkpoint(tmp_path):
    model = qmix(ensemble_size=3, n_envs=2)
    model.set_logger(configure(str(tmp_path / "log"), ["csv"]))
    expert = ExpertExplorationCallback(HungarianPlanner(), warmup_steps=50)  # the defaults otherwise
    eval_cb = EvalCallback(spread(1, seed=99), n_eval_episodes=2, eval_freq=100, log_path=str(tmp_path), verbose=0)
    ckpt = CheckpointCallback(save_freq=150, save_path=str(tmp_path), name_prefix="qmix")
    model.learn(600, callback=CallbackList([expert, eval_cb, ckpt]), log_interval=1)
    assert len(eval_cb.evaluations_results) == 3
    assert model.replay_buffer.size() == 600, "evaluation (and its expert-free predict) stays out of the buffer"
    assert expert.n_queries > 0 and expert.n_expert_steps == model.replay_buffer.expert.sum()
    header = (tmp_path / "log" / "progress.csv").read_text().splitlines()[0].split(",")
    for key in ("expert/query_rate", "expert/n_queries", "expert/failures", "expert/threshold", "train/margin_loss"):
        assert key in header, key
    # Removed at the end, margin restored; a checkpoint saved with the hook installed loads without it.
    assert model.expert_hook is None and model.margin_loss_weight == 0.0
    loaded = QMIX.load(tmp_path / "qmix_300_steps.zip", env=spread())
    assert loaded.expert_hook is None and loaded.ensemble is not None
    loaded.learn(50)  # trains alone


def test_callback_needs_an_ensemble_and_valid_arguments():
    with pytest.raises(ValueError, match="ensemble_size"):
        qmix(ensemble_size=1).learn(10, callback=ExpertExplorationCallback(ConstPlanner()))
    for bad in (
        dict(uncertainty_threshold="high"),
        dict(target_query_rate=0.0),
        dict(plan_horizon=0),
        dict(max_query_fraction=2),
    ):
        with pytest.raises(ValueError):
            ExpertExplorationCallback(ConstPlanner(), **bad)
    with pytest.raises(TypeError, match="planner"):
        ExpertExplorationCallback(object())


def test_expert_steps_are_recorded(tmp_path):
    path = tmp_path / "expert.jsonl"
    plugged = []
    model = qmix(ensemble_size=2)
    cb = ExpertExplorationCallback(
        ConstPlanner(action=2),
        uncertainty_threshold=0.0,
        max_query_fraction=0.5,
        record=True,
        record_path=path,
        recorder=lambda obs, actions: plugged.append((obs["obs"].shape, actions.tolist())),
    )
    model.learn(150, callback=cb)
    lines = [json.loads(line) for line in path.read_text().splitlines()]
    assert len(lines) == len(cb.expert_transitions) == len(plugged) == cb.n_expert_steps > 0
    assert np.asarray(lines[0]["obs"]).shape == (2, 12) and lines[0]["actions"] == [2, 2]
    assert plugged[0] == ((2, 12), [2, 2]) and cb.expert_transitions[0]["state"].shape == (24,)


# ---------------------------------------------------------------------- margin loss
def test_margin_loss_values_and_gradient_raise_the_expert_action():
    model = qmix(ensemble_size=1, margin=0.8)
    q = th.tensor([[[[1.0, 0.0, 0.0], [0.0, 0.0, 0.0]]]])  # (B=1, T=1, N=2, A=3)
    actions, mask, weights = th.tensor([[[0, 0]]]), th.ones(1, 1, 2, 3, dtype=th.bool), th.ones(1, 1)
    # Agent 0 leads by 1 >= 0.8: no loss; agent 1 ties: loss 0.8.
    assert model._margin_loss(q, actions, mask, weights).item() == pytest.approx(0.4)
    assert model._margin_loss(q, actions, mask, th.zeros(1, 1)).item() == 0.0, "only expert steps count"

    obs = th.randn(2, 4, 2, 12)  # (B, T+1, N, obs_dim)
    expert = th.randint(0, 5, (2, 3, 2))
    optimizer = th.optim.Adam(model.policy.agent_net.parameters(), lr=1e-2)

    def gap() -> float:  # Q(a_E) - max_{a != a_E} Q(a), averaged
        with th.no_grad():
            q = model.policy.agent_net.forward_sequence(obs)[:, :-1]
        q_e = q.gather(-1, expert.unsqueeze(-1)).squeeze(-1)
        return (q_e - q.scatter(-1, expert.unsqueeze(-1), -1e9).max(-1).values).mean().item()

    start = gap()
    for _ in range(30):
        q = model.policy.agent_net.forward_sequence(obs)[:, :-1]
        loss = model._margin_loss(q, expert, th.ones(2, 3, 2, 5, dtype=th.bool), th.ones(2, 3))
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    assert gap() > start + 0.5 and gap() > 0


def test_margin_loss_weight_in_train_raises_q_of_the_expert_action():
    def run(margin: float) -> float:
        model = qmix(ensemble_size=1, margin_loss_weight=margin, learning_rate=3e-3, seed=3)

        def hook(obs, actions, uncertainty):  # the "expert" always does no-op
            return np.zeros_like(actions), np.ones(len(actions), bool)

        model.expert_hook = hook
        model.learn(300)
        obs = th.as_tensor(model.replay_buffer.obs[:20, :5].reshape(-1, 2, 12))
        with th.no_grad():
            q, _ = model.policy.agent_net(obs)
        return (q[..., 0] - q[..., 1:].max(-1).values).mean().item()

    assert run(5.0) > run(0.0) + 0.3


# ---------------------------------------------------------------------- saving
def test_save_load_keeps_the_ensemble(tmp_path):
    model = qmix(ensemble_size=3)
    model.learn(200)
    obs = model.get_env().reset()
    before = model.predict_uncertainty(obs)
    model.save(tmp_path / "m.zip")
    loaded = QMIX.load(tmp_path / "m.zip", env=spread())
    assert loaded.ensemble_size == 3 and loaded.ensemble.n_members == 3
    th.testing.assert_close(loaded.ensemble.members.flat, model.ensemble.members.flat)
    th.testing.assert_close(loaded.ensemble.target.flat, model.ensemble.target.flat)
    assert len(loaded.ensemble.optimizer.state) > 0, "optimizer state saved too"
    np.testing.assert_allclose(loaded.predict_uncertainty(obs), before, rtol=1e-5)
    loaded.learn(50, reset_num_timesteps=False)
    assert (loaded.last_uncertainty > 0).all()


def test_vectorized_simple_spread_names_its_task():
    assert get_task(spread()).name == "simple_spread"


def test_ensemble_leaves_the_main_update_unchanged():
    # Members train on detached utilities with their own optimizer and random generators, so the
    # same seed gives the same agents and main mixer with or without an ensemble.
    runs = []
    for size in (1, 3):
        model = qmix(ensemble_size=size, seed=5)
        model.learn(300)
        runs.append((model.replay_buffer.actions.copy(), th.nn.utils.parameters_to_vector(model.policy.online_parameters())))
    np.testing.assert_array_equal(runs[0][0], runs[1][0])
    th.testing.assert_close(runs[0][1], runs[1][1])


def recursive_lambda_returns(rewards, terminated, filled, q_next, gamma, td_lambda):
    """Reference: the TD(lambda) recursion written as a loop over time."""
    targets = th.zeros_like(rewards)
    next_return = q_next[:, -1]
    for t in range(rewards.shape[1] - 1, -1, -1):
        has_next = filled[:, t + 1] if t + 1 < rewards.shape[1] else th.zeros_like(rewards[:, t])
        tail = has_next * next_return + (1 - has_next) * q_next[:, t]
        targets[:, t] = rewards[:, t] + gamma * (1 - terminated[:, t]) * ((1 - td_lambda) * q_next[:, t] + td_lambda * tail)
        next_return = targets[:, t]
    return targets


@pytest.mark.parametrize("td_lambda", [0.0, 0.6, 1.0])
def test_loop_free_lambda_returns_equal_the_recursion(td_lambda):
    gen = th.Generator().manual_seed(0)
    R, T = 6, 7
    rewards, q_next = th.randn(R, T, generator=gen), th.randn(R, T, generator=gen)
    lengths = th.tensor([7, 7, 5, 3, 1, 6])
    filled = (th.arange(T)[None] < lengths[:, None]).float()
    terminated = th.zeros(R, T)
    terminated[1, 6] = terminated[2, 4] = terminated[3, 1] = 1.0  # some end early, some mid-slot
    expected = recursive_lambda_returns(rewards, terminated, filled, q_next, 0.9, td_lambda)
    got = lambda_returns(rewards, terminated, filled, q_next, gamma=0.9, td_lambda=td_lambda)
    th.testing.assert_close(got * filled, expected * filled)


def test_adaptive_threshold_starts_from_the_uncertainties_at_the_end_of_warmup():
    model = qmix(ensemble_size=2, n_envs=4)
    cb = attached(
        model,
        ExpertExplorationCallback(
            ConstPlanner(),
            warmup_steps=1_000,
            warmup_expert_fraction=0.0,
            target_query_rate=0.1,
            window=200,
            max_query_fraction=1.0,
        ),
    )
    rng = np.random.default_rng(0)
    for step in range(250):  # warm-up (4 envs per step): uncertainties rise from ~1 to ~85
        model.num_timesteps = 4 * step
        assert not drive(model, (1 + step / 3) * rng.uniform(0.9, 1.1, size=4)).any()
    model.num_timesteps = 1_000
    drive(model, np.full(4, 100.0))
    # The 0.9 quantile of the last 200 warm-up values (steps 200-249: 68-84 +-10%), not of the first ones (~5).
    assert 75 < cb.threshold < 95, cb.threshold


# ---------------------------------------------------------------------- bootstrapped Q heads
def test_stacked_heads_equal_independent_linear_layers():
    from sb3_qmix.qmix.heads import StackedQHeads

    heads = StackedQHeads(3, n_features=8, n_actions=5)
    x = th.randn(3, 4, 2, 8)
    out = heads(x)
    for k in range(3):
        th.testing.assert_close(out[k], x[k] @ heads.weight[k] + heads.bias[k, 0])
    assert not th.allclose(heads.weight[0], heads.weight[1])


def test_head_ensemble_trains_every_member_and_leaves_the_main_update_unchanged(tmp_path):
    runs = []
    for size, kind in ((1, "mixers"), (3, "heads")):
        model = qmix(ensemble_size=size, seed=5, ensemble_type=kind)
        if size > 1:
            ensemble = model.ensemble
            with th.no_grad():  # every member starts as member 0: only their own bootstrap data can set them apart
                for param in [*ensemble.parameters()]:
                    param.copy_(param[:1].expand_as(param))
            before = ensemble.heads.weight.detach().clone()
        model.learn(300)
        runs.append((model.replay_buffer.actions.copy(), th.nn.utils.parameters_to_vector(model.policy.online_parameters())))
    np.testing.assert_array_equal(runs[0][0], runs[1][0])
    th.testing.assert_close(runs[0][1], runs[1][1])
    assert ((model.ensemble.heads.weight.detach() - before).flatten(1).abs().sum(1) > 0).all(), "every head trained"
    obs = model.get_env().reset()
    uncertainty = model.predict_uncertainty(obs)
    assert uncertainty.shape == (2,) and (uncertainty > 0).all()
    # the heads give each member its own agent utilities: members that started equal now disagree about single
    # agents' actions, because each trained on its own bootstrap draw of the episodes
    feats, _ = model.policy.agent_net.features(th.as_tensor(obs["obs"]))
    with th.no_grad():
        q = model.ensemble.heads(feats.expand(3, *feats.shape))  # (K, n_envs, N, A)
    assert (q.std(dim=0) > 1e-4).all()
    model.save(tmp_path / "heads.zip")
    loaded = QMIX.load(tmp_path / "heads.zip", env=spread())
    assert loaded.ensemble_type == "heads"
    np.testing.assert_allclose(loaded.predict_uncertainty(obs), uncertainty, rtol=1e-5)
    with pytest.raises(ValueError, match="ensemble_type"):
        qmix(ensemble_type="bagging")


def test_head_ensemble_drives_the_expert_callback():
    model = qmix(ensemble_size=3, ensemble_type="heads", n_envs=4, learning_starts=100, buffer_size=2_000)
    cb = ExpertExplorationCallback(HungarianPlanner(), target_query_rate=0.1, max_query_fraction=1.0, warmup_steps=100)
    model.learn(1_200, callback=cb)
    assert 0.04 < cb.n_gated_queries / (cb.n_steps - 100) < 0.2 and cb.n_failures == 0


def test_advice_labels_the_agents_own_steps_and_the_margin_loss_learns_it():
    model = qmix(ensemble_size=2, n_envs=16, learning_starts=0, buffer_size=2_000)
    cb = attached(
        model, ExpertExplorationCallback(ConstPlanner(action=3), max_query_fraction=0.0, advice_fraction=0.5, warmup_steps=0)
    )
    obs = model.env.reset()
    model._last_obs = obs
    agents = np.ones((16, 2), dtype=np.int64)
    executed, used = model.expert_hook(obs, agents, np.zeros(16, dtype=np.float32))
    np.testing.assert_array_equal(executed, agents)  # advice never acts
    assert not used.any() and cb.n_queries == 0 and 3 < cb.n_advice < 13
    labels = model.replay_buffer.pending_labels
    advised = (labels >= 0).all(axis=1)
    assert advised.sum() == cb.n_advice and (labels[advised] == 3).all() and (labels[~advised] == -1).all()
    # in training, the labels reach the buffer and the margin loss raises the advised action
    trained = qmix(ensemble_size=2, n_envs=4, learning_starts=100, buffer_size=2_000)
    advising = ExpertExplorationCallback(
        ConstPlanner(action=3),
        max_query_fraction=0.0,
        advice_fraction=1.0,
        margin_loss_weight=5.0,
        warmup_steps=100,
        warmup_expert_fraction=0.0,
    )
    trained.learn(1_500, callback=advising)
    buf = trained.replay_buffer
    done = buf.complete
    assert (buf.labels[done] == 3).mean() > 0.8
    assert buf.expert[done].sum() == 0, "advised steps are not expert steps"
    obs = trained.get_env().reset()
    actions, _ = trained.predict(obs, deterministic=True)
    assert (actions == 3).mean() > 0.7  # a uniformly random policy: 0.2


def test_default_warmup_is_10k_steps_at_most_a_tenth_of_the_run_and_at_least_learning_starts():
    model = qmix(ensemble_size=2, learning_starts=50)
    cb = ExpertExplorationCallback(ConstPlanner())
    cb.init_callback(model)
    for total, expected in ((200_000, 10_000), (40_000, 4_000), (100, 50)):
        model._total_timesteps = total
        assert cb.warmup_length == expected
    assert ExpertExplorationCallback(ConstPlanner(), warmup_steps=7).warmup_length == 7


def test_old_margin_names_still_work_with_a_deprecation_warning(tmp_path):
    # DQfD's terms: the loss weight lambda is margin_loss_weight, the margin l(a_E, a) is margin.
    with pytest.warns(DeprecationWarning, match="expert_margin is deprecated: use margin_loss_weight"):
        model = qmix(ensemble_size=2, expert_margin=0.7)
    with pytest.warns(DeprecationWarning, match="expert_margin_gap is deprecated: use margin"):
        assert qmix(ensemble_size=2, expert_margin_gap=0.3).margin == 0.3
    assert model.margin_loss_weight == 0.7
    with pytest.warns(DeprecationWarning):
        assert model.expert_margin == 0.7
    with pytest.warns(DeprecationWarning, match="expert_margin_decay is deprecated"):
        cb = ExpertExplorationCallback(ConstPlanner(), expert_margin=2.0, expert_margin_gap=0.5, expert_margin_decay=0.5)
    assert (cb.demonstrations.margin_loss_weight, cb.demonstrations.margin, cb.demonstrations.margin_loss_decay) == (
        2.0,
        0.5,
        0.5,
    )
    model.__dict__["expert_margin"] = 0.9  # a model saved before the rename
    model.save(tmp_path / "old.zip")
    assert QMIX.load(tmp_path / "old.zip").margin_loss_weight == 0.9


def test_action_gap_is_the_nearest_tie_over_agents():
    from sb3_qmix.qmix.action_gap import action_gap, near_tie_score

    q = th.tensor([[[1.0, 0.9, 0.0], [2.0, 0.0, 1.0]], [[5.0, 0.0, 0.0], [3.0, 1.0, 2.5]]])
    mask = th.ones(2, 2, 3, dtype=th.bool)
    assert action_gap(q, mask).tolist() == pytest.approx([0.1, 0.5])
    mask[1, 1, 2] = False  # agent 1's runner-up is masked: its gap is to the next one (3 - 1)
    assert action_gap(q, mask).tolist() == pytest.approx([0.1, 2.0])
    only = th.zeros(1, 1, 3, dtype=th.bool)
    only[0, 0, 0] = True
    assert action_gap(q[:1, :1], only).item() == float("inf") and near_tie_score(th.tensor([float("inf")])).item() == 0.0


def test_action_gap_gate_needs_no_ensemble_and_hands_over_the_near_ties():
    model = qmix(ensemble_size=1, n_envs=4, learning_starts=50)
    seen = []
    cb = ExpertExplorationCallback(ConstPlanner(), gate_signal="action_gap", warmup_steps=100, max_query_fraction=1.0)
    hook = cb._expert_hook

    def spy(obs, actions, uncertainty):
        seen.append(np.array(uncertainty))
        return hook(obs, actions, uncertainty)

    cb._expert_hook = spy  # type: ignore[method-assign]
    model.learn(600, callback=cb)
    assert cb.n_gated_queries > 0 and model.gate_signal == "ensemble_std", "restored after training"
    scores = np.concatenate(seen)
    assert (scores > 0).all() and np.isfinite(scores).all(), "1 / gap of the learner's nearest tie"
    with pytest.raises(ValueError, match="gate_signal must be one of"):
        ExpertExplorationCallback(ConstPlanner(), gate_signal="novelty")
    with pytest.raises(ValueError, match="gate_signal='action_gap'"):
        qmix(ensemble_size=1).learn(10, callback=ExpertExplorationCallback(ConstPlanner()))


def test_random_gate_is_a_blind_control_at_the_same_rate():
    # The control for "the gate aims": the same adaptive threshold and budget, fed uniform scores.
    def run(seed):
        model = qmix(ensemble_size=1, n_envs=4, learning_starts=50, seed=0)
        cb = ExpertExplorationCallback(
            ConstPlanner(), gate_signal="random", warmup_steps=200, plan_horizon=1, seed=seed
        )
        picked = []
        hook = cb._expert_hook

        def spy(obs, actions, uncertainty):
            executed, used = hook(obs, actions, uncertainty)
            if model.num_timesteps >= 200:
                picked.append(used.copy())
            return executed, used

        cb._expert_hook = spy  # type: ignore[method-assign]
        model.learn(3_000, callback=cb)
        return np.concatenate(picked)

    first, again, other = run(1), run(1), run(2)
    assert 0.12 < first.mean() < 0.28, f"about target_query_rate=0.2 of the free steps, got {first.mean():.3f}"
    assert np.array_equal(first, again), "seeded: the same steps"
    assert not np.array_equal(first, other), "another seed picks other steps"
