"""QMIX vs VDN on the two-step cooperative matrix game of the QMIX paper (Rashid et al., 2018).

    python examples/two_step_game.py --total-timesteps 1000

Agent 0's first action picks the second-step state. State 2A pays 7 whatever both agents do;
state 2B pays ``[[0, 1], [1, 8]]``. The optimum (8) needs a non-additive value function: QMIX's
monotonic mixer can represent it, VDN's sum cannot and settles on 7.
"""

from __future__ import annotations

import argparse

from stable_baselines3.common.evaluation import evaluate_policy

from sb3_qmix import QMIX
from sb3_qmix.envs import make_ma_vec_env
from sb3_qmix.envs.two_step import OPTIMAL_RETURN, VDN_RETURN


def train(mixer: str, total_timesteps: int, seed: int) -> float:
    """Train on the two-step game and return the greedy policy's return.

    :param mixer: ``"qmix"`` or ``"vdn"``.
    :param total_timesteps: env steps (one episode is 2 steps).
    :param seed: random seed.
    :return: mean return of the greedy policy.
    """
    env = make_ma_vec_env("two_step_v0", seed=seed)
    model = QMIX(
        "MlpPolicy",
        env,
        mixer=mixer,
        seed=seed,
        learning_starts=min(100, total_timesteps // 2),
        buffer_size=2_000,
        target_update_interval=100,
        # Uniform exploration throughout, as in the paper's Table 1 experiment.
        exploration_initial_eps=1.0,
        exploration_final_eps=1.0,
        normalize_reward=False,
        # The paper's one-step targets and EPyMARL's learning settings (the package defaults are
        # tuned for simple_spread): TD(lambda) would mix in the returns of the uniform exploration
        # policy and bias the values the game is meant to show.
        td_lambda=0.0,
        gamma=0.99,
        learning_rate=5e-4,
        policy_kwargs=dict(hidden_dim=32),
    )
    model.learn(total_timesteps)
    mean_return, _ = evaluate_policy(model, model.get_env(), n_eval_episodes=2, deterministic=True)
    return float(mean_return)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--total-timesteps", type=int, default=1_000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    print(f"optimal return {OPTIMAL_RETURN:g}; best additive (VDN) return {VDN_RETURN:g}")
    for mixer in ("qmix", "vdn"):
        print(f"{mixer}: greedy return {train(mixer, args.total_timesteps, args.seed):g}")


if __name__ == "__main__":
    main()
