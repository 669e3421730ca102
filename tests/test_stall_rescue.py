"""Stall rescue: the expert takes an env whose state the agents' own steps have left unchanged."""

from __future__ import annotations

import numpy as np
import pytest
from test_expert import ConstPlanner, RaisingPlanner, attached, drive, qmix

from sb3_qmix import QMIX, ExpertExplorationCallback
from sb3_qmix.expert.stalls import StallDetector

NEVER = 1e9  # an absolute threshold no uncertainty crosses: only the rescue hands envs over


def rescue_callback(planner=None, **kwargs) -> ExpertExplorationCallback:
    settings = {"uncertainty_threshold": NEVER, "warmup_steps": 0, "stall_steps": 3, **kwargs}
    return ExpertExplorationCallback(planner or ConstPlanner(), **settings)


def moving(model: QMIX, env: int) -> None:
    """Change ``env``'s state before the next step, as a moving team would."""
    model._last_obs["state"][env] += 1.0


def test_a_frozen_env_goes_to_the_expert_for_stall_steps_and_a_moving_one_never():
    model = qmix(ensemble_size=2, n_envs=2)
    cb = attached(model, rescue_callback())
    flags = []
    for _ in range(10):
        flags.append(drive(model, np.zeros(2)))  # drive() keeps the obs: env 0's state is frozen
        moving(model, 1)
    flags = np.array(flags)
    # steps 2-4 each follow an agent step that changed nothing: the rescue starts at step 4 and
    # lasts 3 steps; the expert's own steps do not count, so the next stall is counted from step 7.
    np.testing.assert_array_equal(flags[:, 0], [0, 0, 0, 1, 1, 1, 0, 0, 0, 1])
    assert not flags[:, 1].any()
    assert cb.n_stall_queries == 4 and cb.n_queries == 4 and cb.n_gated_queries == 0 and cb.n_expert_steps == 4


def test_no_rescue_while_warming_up_or_when_off():
    model = qmix(ensemble_size=2, n_envs=2)
    cb = attached(model, rescue_callback(warmup_steps=10**9, warmup_expert_fraction=0.0))
    assert not any(drive(model, np.zeros(2)).any() for _ in range(12)) and cb.n_stall_queries == 0
    model = qmix(ensemble_size=2, n_envs=2)
    cb = attached(model, rescue_callback(stall_steps=0))
    assert not any(drive(model, np.zeros(2)).any() for _ in range(12)) and cb.n_queries == 0


def test_a_new_episode_starts_the_count_again():
    model = qmix(ensemble_size=2, n_envs=1)
    cb = attached(model, rescue_callback())
    drive(model, np.zeros(1))
    drive(model, np.zeros(1))
    drive(model, np.zeros(1))  # two stalled steps counted
    cb.update_locals({"dones": np.array([True])})
    cb.on_step()
    flags = [bool(drive(model, np.zeros(1))[0]) for _ in range(4)]
    assert flags == [False, False, False, True], "the old episode's stalled steps do not count"


def test_a_failing_expert_ends_the_rescue_and_is_counted():
    model = qmix(ensemble_size=2, n_envs=1)
    cb = attached(model, rescue_callback(RaisingPlanner()))
    with pytest.warns(RuntimeWarning, match="the planner failed"):
        flags = [bool(drive(model, np.zeros(1))[0]) for _ in range(8)]
    assert not any(flags), "the agents act where the expert failed"
    # failed at step 4 (the rescue ends at once) and, counted again from 0, at step 8
    assert cb.n_failures == 2 and cb.n_stall_queries == 2 and cb.n_expert_steps == 0


def test_max_queries_cuts_a_rescue_that_does_not_resume():
    model = qmix(ensemble_size=2, n_envs=1)
    cb = attached(model, rescue_callback(max_queries=2))
    flags = [bool(drive(model, np.zeros(1))[0]) for _ in range(8)]
    assert flags == [False, False, False, True, True, False, False, False]
    assert cb.n_stall_queries == 2 and cb.n_queries == 2


def test_stall_counters_survive_a_resume():
    model = qmix(ensemble_size=2, n_envs=1)
    cb = attached(model, rescue_callback())
    for _ in range(4):
        drive(model, np.zeros(1))
    fresh = rescue_callback()
    fresh.load_state_dict(cb.state_dict())
    assert fresh.n_stall_queries == 1


@pytest.mark.parametrize("bad", [-1, 1.5])
def test_bad_stall_steps_is_refused(bad):
    with pytest.raises(ValueError, match="stall_steps must be an integer >= 0"):
        StallDetector(bad)
    with pytest.raises(ValueError, match="stall_steps"):
        rescue_callback(stall_steps=bad)


def test_on_lbf_a_team_pressing_into_the_wall_is_rescued_and_moved_by_the_planner():
    """The real loop on LBF: agents that always go north freeze at the top wall; LbfPlanner moves them."""
    pytest.importorskip("lbforaging")
    from sb3_qmix.envs import make_ma_vec_env
    from sb3_qmix.planners import LbfPlanner

    env = make_ma_vec_env("lbforaging:Foraging-8x8-2p-2f-coop-v3", n_envs=2, seed=3, vectorized=True)
    model = QMIX("MlpPolicy", env, ensemble_size=2, seed=0, learning_starts=10**6, policy_kwargs=dict(hidden_dim=16))
    cb = attached(model, rescue_callback(LbfPlanner(), stall_steps=2))
    obs = env.reset()
    north = np.ones((2, 2), dtype=np.int64)
    states, flags = [], []
    for _ in range(40):
        model._last_obs = obs
        executed, used = model.expert_hook(obs, north, np.zeros(2, dtype=np.float32))
        states.append(obs["state"].copy())
        flags.append(used.copy())
        obs, _, dones, _ = env.step(executed)
        cb.update_locals({"dones": dones})
        cb.on_step()
    states, flags = np.array(states), np.array(flags)
    assert cb.n_stall_queries > 0 and cb.n_failures == 0
    for t, e in zip(*np.nonzero(flags[1:] & ~flags[:-1]), strict=True):  # (t + 1: a rescue's first step)
        assert (states[t + 1, e] == states[t, e]).all() and (states[t, e] == states[t - 1, e]).all(), (
            "a rescue starts only after two agent steps that changed nothing"
        )
    rescued_steps = np.flatnonzero(flags[:-1, 0])
    assert any((states[t + 1, 0] != states[t, 0]).any() for t in rescued_steps), "the planner moves the frozen team"
