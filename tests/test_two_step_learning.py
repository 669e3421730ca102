"""Learning on the QMIX paper's two-step game: QMIX finds the optimum (8), VDN settles on 7."""

from __future__ import annotations

import pytest
import torch as th
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_qmix import QMIX
from sb3_qmix.envs import make_ma_vec_env
from sb3_qmix.envs.two_step import OPTIMAL_RETURN, VDN_RETURN


def train_two_step(policy: str, mixer: str, seed: int, steps: int = 1_000) -> float:
    return fit_two_step(policy, mixer, seed, steps)[1]


def fit_two_step(policy: str, mixer: str, seed: int, steps: int = 1_000, **agent_kwargs) -> tuple[QMIX, float]:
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
        # One-step targets, as in the paper: TD(lambda) would mix in the returns of the uniform
        # exploration policy and bias the values it is meant to recover.
        td_lambda=0.0,
        gamma=0.99,
        learning_rate=5e-4,
        policy_kwargs=dict(hidden_dim=32, **agent_kwargs),
    )
    model.learn(steps)
    mean_return, _ = evaluate_policy(model, model.get_env(), n_eval_episodes=2, deterministic=True)
    return model, mean_return


@pytest.mark.parametrize("policy", ["MlpPolicy", "RnnPolicy", "AttnPolicy"])
def test_qmix_learns_the_optimal_joint_policy(policy):
    assert train_two_step(policy, "qmix", seed=0) == OPTIMAL_RETURN


def test_lstm_variant_learns_the_optimal_joint_policy():
    # The paper's experiment 1 swaps the GRU for an LSTM; it must solve the known-answer task too.
    model, mean_return = fit_two_step("RnnPolicy", "qmix", seed=0, rnn_type="lstm")
    assert model.policy.agent_net.rnn_type == "lstm"
    assert mean_return == pytest.approx(8.0)


def test_td_target_uses_the_stored_actions():
    # The paper's code used max over actions in the TD loss, which makes every joint action of
    # state 2B look worth 8. Fitting the stored actions recovers the payoff matrix instead.
    model, _ = fit_two_step("MlpPolicy", "qmix", seed=0)
    state_2b = th.tensor([[0.0, 0.0, 1.0]])
    obs = state_2b.expand(2, 3).unsqueeze(0)  # (1, n_agents, obs_dim)
    with th.no_grad():
        q, _ = model.policy.agent_net(obs)
        q_tot = {
            (a0, a1): model.policy.mixer(th.stack([q[0, 0, a0], q[0, 1, a1]]).view(1, 2), state_2b).item()
            for a0 in (0, 1)
            for a1 in (0, 1)
        }
    assert q_tot[(1, 1)] == pytest.approx(8.0, abs=0.5)
    assert q_tot[(0, 0)] < 4.0, q_tot


@pytest.mark.parametrize("policy", ["MlpPolicy", "RnnPolicy", "AttnPolicy"])
def test_vdn_settles_on_the_suboptimal_policy(policy):
    assert train_two_step(policy, "vdn", seed=0) == VDN_RETURN


@pytest.mark.slow
@pytest.mark.parametrize("seed", [1, 2, 3, 4])
@pytest.mark.parametrize("policy", ["MlpPolicy", "RnnPolicy", "AttnPolicy"])
def test_two_step_results_hold_across_seeds(policy, seed):
    # 2,000 steps: at 1,000 (enough for seed 0) QMIX-Mlp still sits at 7 on seeds 2 and 3.
    assert train_two_step(policy, "qmix", seed=seed, steps=2_000) == OPTIMAL_RETURN
    assert train_two_step(policy, "vdn", seed=seed, steps=2_000) == VDN_RETURN
