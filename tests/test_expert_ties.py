"""Equally good expert actions: the grid planners' ties, their way into the buffer, and the margin loss over them."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th

from sb3_qmix import QMIX, ExpertExplorationCallback
from sb3_qmix.envs import make_ma_vec_env
from sb3_qmix.planners import LbfPlanner
from sb3_qmix.planners.lbf import EAST, LOAD, MOVES, NONE, SOUTH
from sb3_qmix.qmix.margin import large_margin_loss

pytest.importorskip("lbforaging")

LBF = "lbforaging:Foraging-8x8-2p-2f-coop-v3"
FAST = dict(learning_starts=50, batch_size=4, buffer_size=2_000, target_update_interval=50, policy_kwargs=dict(hidden_dim=16))


def _state(food: list[tuple[int, int, int]], players: list[tuple[int, int, int]], size: int = 8) -> np.ndarray:
    """An LBF global state (``lbf_state``'s layout) with these food items and players."""
    return np.array([size, size, *np.ravel(food), *np.ravel(players)], dtype=np.float32)


# ---------------------------------------------------------------------- the margin loss over a set
def test_margin_loss_over_ties_is_zero_when_a_tied_action_leads():
    # agent 0: the label (action 0) trails action 1, a tie, which leads the rest by 1 >= margin
    q = th.tensor([[[[0.0, 2.0, 1.0, 1.0]]]])  # (B=1, T=1, N=1, A=4)
    label, mask, weights = th.tensor([[[0]]]), th.ones(1, 1, 1, 4, dtype=th.bool), th.ones(1, 1)
    ties = th.tensor([[[[True, True, False, False]]]])
    assert large_margin_loss(q, label, mask, weights, 0.8).item() == pytest.approx(2.8)  # one label: 2 + 0.8
    assert large_margin_loss(q, label, mask, weights, 0.8, ties).item() == pytest.approx(0.0)
    # no ties recorded (all False) is the one-label loss
    no_ties = th.zeros_like(ties)
    assert large_margin_loss(q, label, mask, weights, 0.8, no_ties).item() == pytest.approx(2.8)
    # a tie the mask forbids is not good: the label alone counts again
    forbid = mask.clone()
    forbid[..., 1] = False
    assert large_margin_loss(q, label, forbid, weights, 0.8, ties).item() == pytest.approx(1.8)  # 1 + 0.8 - 0


def test_margin_loss_over_ties_pushes_outsiders_below_the_best_tie():
    q = th.tensor([[[[0.0, 0.5, 1.0]]]], requires_grad=True)  # action 2 is outside the set {0, 1}
    ties = th.tensor([[[[True, True, False]]]])
    loss = large_margin_loss(q, th.tensor([[[0]]]), th.ones(1, 1, 1, 3, dtype=th.bool), th.ones(1, 1), 0.8, ties)
    assert loss.item() == pytest.approx(1.0 + 0.8 - 0.5)  # the outsider plus the margin, over the best tie
    loss.backward()
    assert q.grad.tolist() == [[[[0.0, -1.0, 1.0]]]]  # raise the best tie (not the label), lower the outsider


# ---------------------------------------------------------------------- LbfPlanner's ties
def test_lbf_ties_are_the_moves_as_short_as_the_planned_one():
    planner = LbfPlanner()
    mask = np.ones((2, 6), dtype=np.int8)
    mask[:, LOAD] = 0
    # agent 0 at (0, 0) heads for a cell next to the item at (4, 4): south and east both shorten its path
    state = _state([(4, 4, 2), (-1, -1, 0)], [(0, 0, 1), (7, 7, 1)])
    actions, info = planner.plan_env(state, mask)
    ties = info["ties"]
    assert ties[0, actions[0]] and ties[1, actions[1]], "the planned action is always a tie"
    assert set(np.flatnonzero(ties[0])) == {SOUTH, EAST}
    assert not ties[:, LOAD].any(), "an action the mask forbids is never a tie"


def test_lbf_ties_let_a_waiting_agent_load():
    planner = LbfPlanner()
    mask = np.ones((2, 6), dtype=np.int8)
    # agent 0 stands next to the level-2 item; agent 1 (it needs both) is still on its way
    state = _state([(4, 4, 2), (-1, -1, 0)], [(3, 4, 1), (7, 0, 1)])
    actions, info = planner.plan_env(state, mask)
    assert actions[0] == NONE and set(np.flatnonzero(info["ties"][0])) == {NONE, LOAD}
    assert set(np.flatnonzero(info["ties"][1])) - {int(actions[1])} <= set(MOVES), "the walker's ties are moves"
    mask[0, LOAD] = 0
    _, info = planner.plan_env(state, mask)
    assert set(np.flatnonzero(info["ties"][0])) == {NONE}


def test_every_lbf_tie_shortens_the_path_to_the_agents_target_by_one():
    env = make_ma_vec_env("lbforaging:Foraging-8x8-3p-2f-v3", n_envs=4, seed=3)
    planner = LbfPlanner(env)
    obs, rng, n_tied = env.reset(), np.random.default_rng(0), 0
    for _ in range(60):
        actions, ties = planner.predict_with_ties(obs)
        np.testing.assert_array_equal(actions, planner.predict(obs)[0])  # the same plan as predict
        assert ties[np.arange(4)[:, None], np.arange(3)[None], actions].all()
        assert not (ties & ~obs["action_mask"].astype(bool)).any()
        for e in range(4):
            planned, info = planner.plan_env(obs["state"][e], obs["action_mask"][e])
            world = planner.task.parse_state(obs["state"][e], 3)
            blocked = np.zeros(world.n_rows * world.n_cols, dtype=bool)
            for r, c, _ in world.food:
                blocked[world.cell(int(r), int(c))] = True
            for i in range(3):
                others = set(np.flatnonzero(ties[e, i])) - {int(planned[i])}
                n_tied += len(others)
                assert others <= set(MOVES) | {LOAD}
                if LOAD in others:  # loading while it waits on its cell for the group
                    assert planned[i] == NONE and world.cell(*map(int, world.pos[i])) == info["targets"][i]
                for move in others & set(MOVES):
                    dist = planner.distances(world, info["targets"][i], blocked)
                    r, c = map(int, world.pos[i])
                    dr, dc = MOVES[move]
                    assert dist[world.cell(r + dr, c + dc)] == dist[world.cell(r, c)] - 1
        played = np.where(rng.random(actions.shape) < 0.2, rng.integers(0, 6, actions.shape), actions)
        obs, *_ = env.step(played)
    assert n_tied > 20  # ties are common, so the check above has cases


# ---------------------------------------------------------------------- the callback and the buffer
def test_label_ties_store_the_experts_ties_with_its_steps_and_train():
    env = make_ma_vec_env(LBF, n_envs=4, seed=0)
    model = QMIX("MlpPolicy", env, ensemble_size=2, seed=0, **FAST)
    callback = ExpertExplorationCallback(LbfPlanner(env), label_ties=True, warmup_steps=300)
    model.learn(800, callback=callback)
    buf = model.replay_buffer
    filled = np.arange(buf.ties.shape[1])[None] < buf.lengths[:, None]  # (slots, steps)
    expert = (buf.expert > 0) & filled
    assert expert.sum() > 100 and model._n_updates > 0
    ties, labels = buf.ties[expert], buf.labels[expert]  # (k, n_agents, 6), (k, n_agents)
    assert np.take_along_axis(ties, labels[..., None], -1).all(), "an expert step's label is one of its ties"
    assert (ties.sum(-1) > 1).mean() > 0.1, "and often not the only one"
    assert not buf.ties[~expert & filled].any(), "the learner's own steps have none"
    batch = buf.sample(4)
    assert batch.ties is not None and batch.ties.shape == batch.action_mask[:, :-1].shape


def test_label_ties_needs_a_planner_that_tells_them():
    class Plain:
        def predict(self, observation, state=None, episode_start=None, deterministic=True):
            return np.zeros(observation["action_mask"].shape[:2], dtype=np.int64), state

    with pytest.raises(TypeError, match="predict_with_ties.*Fix: use a grid planner"):
        ExpertExplorationCallback(Plain(), label_ties=True)


def test_unusable_ties_are_a_counted_failure_not_a_crash():
    class BadTies(LbfPlanner):
        def predict_with_ties(self, observation):
            actions, _ = self.predict(observation)
            return actions, np.ones((1, 2, 3), dtype=bool)  # the wrong shape

    env = make_ma_vec_env(LBF, n_envs=2, seed=0)
    model = QMIX("MlpPolicy", env, ensemble_size=2, seed=0, **FAST)
    callback = ExpertExplorationCallback(BadTies(env), label_ties=True, warmup_steps=100)
    with pytest.warns(RuntimeWarning, match="ties of shape"):
        model.learn(200, callback=callback)
    assert callback.n_failures == callback.n_queries > 0 and callback.n_expert_steps == 0
    assert not model.replay_buffer.ties.any()
    assert model.replay_buffer.sample(2).ties is None, "no ties stored: samples skip the all-False copy"


def test_a_buffer_saved_before_ties_loads_with_none_and_samples():
    env = make_ma_vec_env(LBF, n_envs=2, seed=0)
    model = QMIX("MlpPolicy", env, ensemble_size=2, seed=0, **FAST)
    model.learn(120)
    state = dict(model.replay_buffer.__dict__)
    del state["ties"], state["pending_ties"], state["any_ties"]  # what an earlier version pickled
    old = type(model.replay_buffer).__new__(type(model.replay_buffer))
    old.__setstate__(state)
    assert old.ties.shape == (*old.labels.shape, 6) and not old.ties.any() and not old.any_ties
    batch = old.sample(4)
    assert batch.ties is None and batch.labels.shape == batch.action_mask[:, :-1].shape[:-1]
