"""Learning on the QMIX paper's two-step game: QMIX finds the optimum (8), VDN settles on 7."""

from __future__ import annotations

import pytest
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_qmix import QMIX
from sb3_qmix.envs import make_ma_vec_env
from sb3_qmix.envs.two_step import OPTIMAL_RETURN, VDN_RETURN


def train_two_step(policy: str, mixer: str, seed: int, steps: int = 1_000) -> float:
    env = make_ma_vec_env("two_step_v0", seed=seed)
    model = QMIX(
        policy,
        env,
        mixer=mixer,
        seed=seed,
        learning_starts=100,
        buffer_size=2_000,
        target_update_interval=100,
        # Uniform exploration throughout, as in the paper's Table 1 experiment.
        exploration_initial_eps=1.0,
        exploration_final_eps=1.0,
        normalize_reward=False,
        policy_kwargs=dict(hidden_dim=32),
    )
    model.learn(steps)
    mean_return, _ = evaluate_policy(model, model.get_env(), n_eval_episodes=2, deterministic=True)
    return mean_return


@pytest.mark.parametrize("policy", ["MlpPolicy", "RnnPolicy", "AttnPolicy"])
def test_qmix_learns_the_optimal_joint_policy(policy):
    assert train_two_step(policy, "qmix", seed=0) == OPTIMAL_RETURN


@pytest.mark.parametrize("policy", ["MlpPolicy", "RnnPolicy", "AttnPolicy"])
def test_vdn_settles_on_the_suboptimal_policy(policy):
    assert train_two_step(policy, "vdn", seed=0) == VDN_RETURN


@pytest.mark.slow
@pytest.mark.parametrize("seed", [1, 2, 3, 4])
@pytest.mark.parametrize("policy", ["MlpPolicy", "RnnPolicy", "AttnPolicy"])
def test_two_step_results_hold_across_seeds(policy, seed):
    assert train_two_step(policy, "qmix", seed=seed) == OPTIMAL_RETURN
    assert train_two_step(policy, "vdn", seed=seed) == VDN_RETURN
