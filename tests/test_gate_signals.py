"""Gate signals (sb3_qmix.expert.signals) and the regret labeller (sb3_qmix.expert.regret)."""

from __future__ import annotations

import copy

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces

from sb3_qmix import QMIX
from sb3_qmix.envs import make_ma_vec_env
from sb3_qmix.expert.regret import collect_greedy_states, regret_labels, rollout_returns, stack
from sb3_qmix.expert.signals import (
    ExpertAdvantageModel,
    GridNovelty,
    greedy_value_and_gap,
    lbf_features,
    per_agent_std,
    roc_auc,
    stratified_auc,
    top_precision,
)


# ---------------------------------------------------------------- AUC and precision, by hand
def test_roc_auc_hand_computed() -> None:
    # positives {0.35, 0.8} against negatives {0.1, 0.4}: 0.35 beats 0.1 only, 0.8 beats both -> 3 of 4 pairs
    assert roc_auc(np.array([0.1, 0.4, 0.35, 0.8]), np.array([0, 0, 1, 1])) == pytest.approx(0.75)
    # a tie counts half: the positive 1 ties the negative 1 (1/2) and beats the negative 0 (1) -> 0.75
    assert roc_auc(np.array([1.0, 1.0, 0.0]), np.array([1, 0, 0])) == pytest.approx(0.75)
    assert roc_auc(np.array([3.0, 2.0, 1.0]), np.array([1, 1, 0])) == 1.0
    assert roc_auc(np.array([3.0, 2.0, 1.0]), np.array([0, 0, 1])) == 0.0
    assert np.isnan(roc_auc(np.array([1.0, 2.0]), np.array([1, 1])))


def test_stratified_auc_compares_within_strata() -> None:
    # the score is the stratum itself: perfect overall, uninformative within each stratum
    scores = np.array([0.0, 0.0, 1.0, 1.0])
    labels = np.array([0, 1, 0, 1])
    assert stratified_auc(scores, labels, np.array([0, 0, 1, 1])) == pytest.approx(0.5)
    # stratum 0: 1 pair, right (AUC 1); stratum 1: 2x1 pairs, one right one wrong (AUC 0.5) -> (1 + 1) / 3
    scores = np.array([0.0, 1.0, 0.45, 0.5, 0.4])
    labels = np.array([0, 1, 0, 1, 1])
    strata = np.array([0, 0, 1, 1, 1])
    assert roc_auc(scores[2:], labels[2:]) == pytest.approx(0.5)
    assert stratified_auc(scores, labels, strata) == pytest.approx(2 / 3)


def test_top_precision_hand_computed() -> None:
    scores = np.arange(10.0)  # 9 is the highest
    labels = np.array([1, 1, 1, 1, 1, 0, 0, 1, 0, 1])
    assert top_precision(scores, labels, 0.2) == pytest.approx(0.5)  # picks 9 (1) and 8 (0)
    assert top_precision(scores, labels, 0.05) == pytest.approx(1.0)  # ceil(0.5) = 1 pick: 9
    assert top_precision(scores, labels, 0.5) == pytest.approx(0.4)  # 9, 8, 7, 6, 5: two positives
    # ties at the cut share the picks: a constant signal scores the base rate
    assert top_precision(np.zeros(10), labels, 0.2) == pytest.approx(labels.mean())
    # top 2 of [5, 3, 3, 3]: the 5 (positive) and one of three tied 3s, one of them positive -> (1 + 1/3) / 2
    assert top_precision(np.array([5.0, 3.0, 3.0, 3.0]), np.array([1, 1, 0, 0]), 0.5) == pytest.approx(2 / 3)
    with pytest.raises(ValueError, match="fraction"):
        top_precision(scores, labels, 0.0)


# ---------------------------------------------------------------- regret, on a corridor with a known answer
class Corridor(gym.Env):
    """Walk right to the goal at cell 3 for a reward of 1 (once); episodes last 8 steps.

    Every step also pays a noise reward from the env's own generator, whatever the action, so only
    a copy with the generator's state replays the same returns.
    """

    GOAL, LIMIT = 3, 8

    def __init__(self) -> None:
        self.observation_space = spaces.Dict(
            {"obs": spaces.Box(0, 10, (1, 2)), "state": spaces.Box(0, 10, (2,)), "action_mask": spaces.MultiBinary((1, 2))}
        )
        self.action_space = spaces.MultiDiscrete([2])
        self.x, self.t, self.reached = 0, 0, False

    def _obs(self) -> dict[str, np.ndarray]:
        state = np.array([self.x, self.t], dtype=np.float32)
        return {"obs": state[None], "state": state, "action_mask": np.ones((1, 2), dtype=np.int8)}

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x, self.t, self.reached = 0, 0, False
        return self._obs(), {}

    def step(self, action):
        self.t += 1
        self.x += int(np.asarray(action).reshape(-1)[0])
        reward = float(self.np_random.normal())
        if self.x >= self.GOAL and not self.reached:
            self.reached, reward = True, reward + 1.0
        return self._obs(), reward, False, self.t >= self.LIMIT, {}


class Const:
    """Always action ``a``."""

    def __init__(self, a: int) -> None:
        self.a = a

    def predict(self, observation, deterministic=True):
        return np.full((len(observation["state"]), 1), self.a, dtype=np.int64), None


def test_regret_labels_known_answer() -> None:
    env = Corridor()
    states = collect_greedy_states(env, Const(0), n_episodes=1, seed=3)  # the learner stands still
    assert len(states.envs) == Corridor.LIMIT and states.step == list(range(Corridor.LIMIT))
    # the expert walks right: from step t it reaches the goal after 3 steps if the episode lasts (t <= 5)
    labels = regret_labels(states.envs, states.observations, Const(0), Const(1), expert_steps=5)
    expected = np.array([1.0 if t + Corridor.GOAL <= Corridor.LIMIT else 0.0 for t in states.step])
    np.testing.assert_allclose(labels.regret, expected, atol=1e-12)
    # the learner-alone arm replays the recorded episode, noise included: the copies are exact
    np.testing.assert_allclose(labels.learner, states.to_go, atol=1e-12)
    # two expert steps do not reach the goal, and the learner stands still after them: no regret
    np.testing.assert_allclose(regret_labels(states.envs, states.observations, Const(0), Const(1), 2).regret, 0.0, atol=1e-12)
    # the copies are untouched by labelling: labelling again gives the same answer
    np.testing.assert_allclose(regret_labels(states.envs, states.observations, Const(0), Const(1), 5).regret, expected)


def test_a_copy_without_the_generator_would_not_replay() -> None:
    # the check the labeller relies on is not vacuous: a fresh generator gives other noise
    env = Corridor()
    env.reset(seed=1)
    twin = copy.deepcopy(env)
    twin.np_random = np.random.default_rng(99)
    a = rollout_returns([copy.deepcopy(env)], [env._obs()], Const(0))
    b = rollout_returns([twin], [env._obs()], Const(0))
    assert a[0] != pytest.approx(b[0])


def test_rollout_needs_an_expert_for_expert_steps() -> None:
    env = Corridor()
    obs, _ = env.reset(seed=0)
    with pytest.raises(ValueError, match="expert"):
        rollout_returns([env], [obs], Const(0), None, expert_steps=2)


def test_lbf_copies_replay_the_same_future() -> None:
    pytest.importorskip("lbforaging")
    vec = make_ma_vec_env("lbforaging:Foraging-8x8-2p-2f-coop-v3", n_envs=1, seed=0, vectorized=False)
    env = vec.envs[0].env  # the adapter inside the Monitor
    env.reset(seed=5)
    rng = np.random.default_rng(0)
    for _ in range(3):
        env.step(rng.integers(0, 6, size=2))
    a, b = copy.deepcopy(env), copy.deepcopy(env)
    for _ in range(10):
        action = rng.integers(0, 6, size=2)
        oa, ra, *_ = a.step(action)
        ob, rb, *_ = b.step(action)
        assert ra == rb and all(np.array_equal(oa[k], ob[k]) for k in oa)


# ---------------------------------------------------------------- novelty on LBF states
def lbf_state(agents, food, rows: int = 8, cols: int = 8) -> np.ndarray:
    """An LBF global state: header, (row, col, level) per food slot (eaten: -1, -1, 0), per agent."""
    out = [rows, cols]
    for f in food:
        out += [*f, 1] if f is not None else [-1, -1, 0]
    for a in agents:
        out += [*a, 1]
    return np.array(out, dtype=np.float32)


def test_grid_novelty_counts() -> None:
    seen = lbf_state([(1, 1), (2, 2)], [(4, 4), None])
    novelty = GridNovelty(2, "cells")
    novelty.update([seen, seen])
    np.testing.assert_allclose(novelty(np.stack([seen, lbf_state([(1, 2), (2, 2)], [(4, 4), None])])), [1 / np.sqrt(3), 1.0])
    # the food counts: same agents, other food -> new
    assert novelty(lbf_state([(1, 1), (2, 2)], [(5, 5), None]))[0] == 1.0
    offsets = GridNovelty(2, "offsets")
    offsets.update([seen])
    # the whole scene moved by (1, 1): new cells, the same offsets
    shifted = lbf_state([(2, 2), (3, 3)], [(5, 5), None])
    assert offsets(shifted)[0] == pytest.approx(1 / np.sqrt(2))
    nearest = GridNovelty(2, "nearest")
    nearest.update([seen])
    assert nearest(shifted)[0] == pytest.approx(1 / np.sqrt(2))  # the same offsets to the nearest food
    assert nearest(lbf_state([(1, 1), (0, 4)], [(4, 4), None]))[0] == 1.0  # agent 1's offset (4, 0) is new
    assert nearest(lbf_state([(1, 1), (2, 2)], [(4, 4), (7, 7)]))[0] == 1.0  # two foods left: new
    with pytest.raises(ValueError, match="key"):
        GridNovelty(2, "pixels")


def test_lbf_features_hand_computed() -> None:
    state = lbf_state([(1, 1), (3, 4)], [(4, 4), None])
    # 20% of the episode left, 1 food; distances / (8 + 8): agent 0 -> 6, agent 1 -> 1, eaten slots -1;
    # food 0 has agent 1 (level 1) next to it against its level 1: 0; the eaten slot: 0
    expected = [0.2, 1, 6 / 16, -1, 1 / 16, -1, 0, 0]
    np.testing.assert_allclose(lbf_features(state[None], np.array([40]), 2)[0], expected, rtol=1e-6)


# ---------------------------------------------------------------- per-agent std and the advantage model
def test_per_agent_std_shapes_and_errors() -> None:
    env = make_ma_vec_env("simple_spread_v3", n_envs=2, seed=0, env_kwargs=dict(N=2, max_cycles=10), vectorized=True)
    obs = env.reset()
    for ensemble_type in ("mixers", "heads"):
        model = QMIX("MlpPolicy", env, ensemble_size=3, ensemble_type=ensemble_type, seed=0, policy_kwargs=dict(hidden_dim=16))
        value = per_agent_std(model, obs)
        assert value.shape == (2,) and np.all(value > 0)
    q_tot, gap = greedy_value_and_gap(model, obs)
    assert q_tot.shape == gap.shape == (2,) and np.all(gap >= 0)
    with pytest.raises(ValueError, match="ensemble_size"):
        per_agent_std(QMIX("MlpPolicy", env, seed=0, policy_kwargs=dict(hidden_dim=16)), obs)


def test_advantage_model_learns_a_separable_rule_and_refuses_predict_before_fit() -> None:
    rng = np.random.default_rng(0)
    x = rng.normal(size=(400, 3)).astype(np.float32)
    y = (x[:, 0] + 0.5 * x[:, 1] > 0).astype(float)
    model = ExpertAdvantageModel(epochs=200).fit(x[:300], y[:300])
    assert roc_auc(model.predict(x[300:]), y[300:]) > 0.95
    np.testing.assert_allclose(model.predict(x[:5]), 1 / (1 + np.exp(-model.logit(x[:5]))))
    with pytest.raises(RuntimeError, match="fit"):
        ExpertAdvantageModel().predict(x)


def test_stack_batches_dict_observations() -> None:
    obs = stack([{"a": np.zeros(2)}, {"a": np.ones(2)}])
    np.testing.assert_array_equal(obs["a"], [[0, 0], [1, 1]])
