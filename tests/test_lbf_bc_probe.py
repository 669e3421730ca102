"""benchmarks/lbf_bc_probe.py: the allocation an oracle clone is told, and the clone it plays."""

from __future__ import annotations

import numpy as np
import torch as th
from benchmark_scripts import load_benchmark

from sb3_qmix.envs import make_ma_vec_env
from sb3_qmix.envs.grid_states import lbf_layout
from sb3_qmix.planners import LbfPlanner
from sb3_qmix.qmix.agents import MlpAgent


def probe_module():
    return load_benchmark("lbf_bc_probe")


def test_allocation_features_point_at_the_planned_item_and_cell():
    probe = probe_module()
    env = make_ma_vec_env("lbforaging:Foraging-8x8-3p-2f-v3", n_envs=4, seed=3)
    oracle = probe.AllocationOracle(LbfPlanner(env))
    obs = env.reset()
    rng = np.random.default_rng(0)
    checked = 0
    for _ in range(30):
        actions, ties, features = oracle.plan(obs)
        assert features.shape == (4, 3, probe.AllocationOracle.n_features)
        np.testing.assert_array_equal(actions, LbfPlanner(env).predict_with_ties(obs)[0])  # same plan as the planner
        assert ties[np.arange(4)[:, None], np.arange(3), actions].all()
        for e in range(4):
            _, _, foods, players = lbf_layout(obs["state"][e], 3)
            items = {tuple(f[:2]) for f in foods if f[2] > 0}
            for i in range(3):
                own = players[i, :2]
                if features[e, i, 4]:
                    item = own + features[e, i, 2:4]
                    cell = own + features[e, i, :2]
                    assert tuple(item) in items  # a real remaining item
                    if np.abs(cell - own).sum():  # a member with a side cell: next to its item
                        assert np.abs(cell - item).sum() == 1
                    checked += 1
                else:
                    np.testing.assert_array_equal(features[e, i, 2:4], 0)
        played = np.where(rng.random(actions.shape) < 0.2, rng.integers(0, 6, actions.shape), actions)
        obs, _, _, _ = env.step(played)
    env.close()
    assert checked > 100


def test_expert_rollouts_record_one_allocation_per_step_and_the_clone_plays_valid_actions():
    probe = probe_module()
    env = make_ma_vec_env("lbforaging:Foraging-8x8-2p-2f-coop-v3", n_envs=2, seed=1)
    oracle = probe.AllocationOracle(LbfPlanner(env))
    obs, actions, ties = probe.expert_rollouts(env, oracle, 40, 0.1, 0)
    allocation = np.concatenate(oracle.recorded)[: len(obs)]
    assert allocation.shape == (40, 2, probe.AllocationOracle.n_features) and actions.shape == (40, 2)
    net = MlpAgent(obs.shape[-1] + allocation.shape[-1], 2, 6)
    clone = probe.OracleClone(net, probe.AllocationOracle(LbfPlanner(env)))
    step_obs = env.reset()
    step_obs["action_mask"][:, :, 5] = False  # the clone must respect the mask it is given
    chosen, _ = clone.predict(step_obs)
    assert chosen.shape == (2, 2) and (chosen != 5).all()
    with th.no_grad():
        assert net(th.zeros(1, 2, obs.shape[-1] + allocation.shape[-1]))[0].shape == (1, 2, 6)
    env.close()
