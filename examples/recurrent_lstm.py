"""A recurrent (LSTM) QMIX agent, and how its hidden state goes through ``predict``.

    python examples/recurrent_lstm.py --total-timesteps 50000

``RnnPolicy`` uses a GRU by default; ``policy_kwargs=dict(rnn_type="lstm")`` selects an LSTM.
Training unrolls each sampled episode over time from a zero state. When acting, ``predict``
takes the previous hidden state and ``episode_start`` (which zeroes it), like sb3-contrib's
RecurrentPPO; ``evaluate_policy`` passes both.
"""

from __future__ import annotations

import argparse

import numpy as np
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_qmix import QMIX
from sb3_qmix.envs import make_ma_vec_env


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--total-timesteps", type=int, default=50_000)
    parser.add_argument("--learning-starts", type=int, default=1_000)
    parser.add_argument("--hidden-dim", type=int, default=64)
    parser.add_argument("--n-eval-episodes", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    env = make_ma_vec_env("simple_spread_v3", n_envs=1, seed=args.seed)
    model = QMIX(
        "RnnPolicy",
        env,
        policy_kwargs=dict(rnn_type="lstm", hidden_dim=args.hidden_dim),
        learning_starts=args.learning_starts,
        seed=args.seed,
    )
    model.learn(total_timesteps=args.total_timesteps)

    # Manual loop: carry the hidden state between calls, reset it where an episode starts.
    obs = env.reset()
    hidden = None
    episode_start = np.ones((env.num_envs,), dtype=bool)
    episode_return, done = 0.0, False
    while not done:
        actions, hidden = model.predict(obs, state=hidden, episode_start=episode_start, deterministic=True)
        obs, rewards, dones, _ = env.step(actions)
        episode_start = dones
        episode_return += float(rewards[0])
        done = bool(dones[0])
    assert hidden is not None
    # LSTM state is [h | c] per agent: (n_envs, n_agents, 2 * hidden_dim).
    print(f"hidden state shape {tuple(hidden.shape)}; one episode's team return {episode_return:.2f}")

    mean_return, std_return = evaluate_policy(model, env, n_eval_episodes=args.n_eval_episodes, deterministic=True)
    print(f"mean team return over {args.n_eval_episodes} episodes: {mean_return:.2f} +/- {std_return:.2f}")


if __name__ == "__main__":
    main()
