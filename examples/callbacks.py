"""QMIX with SB3's EvalCallback and CheckpointCallback.

    python examples/callbacks.py --total-timesteps 100000 --log-dir logs/qmix

Evaluation runs on a separate env, so its episodes never reach the replay buffer.
"""

from __future__ import annotations

import argparse
import os

from stable_baselines3.common.callbacks import CallbackList, CheckpointCallback, EvalCallback

from sb3_qmix import QMIX
from sb3_qmix.envs import make_ma_vec_env


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--total-timesteps", type=int, default=100_000)
    parser.add_argument("--learning-starts", type=int, default=1_000)
    parser.add_argument("--eval-freq", type=int, default=5_000, help="env steps between evaluations")
    parser.add_argument("--save-freq", type=int, default=25_000, help="env steps between checkpoints")
    parser.add_argument("--n-eval-episodes", type=int, default=10)
    parser.add_argument("--log-dir", default="logs/qmix_callbacks")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    train_env = make_ma_vec_env("simple_spread_v3", n_envs=1, seed=args.seed)
    eval_env = make_ma_vec_env("simple_spread_v3", n_envs=1, seed=args.seed + 1000)

    eval_callback = EvalCallback(
        eval_env,
        n_eval_episodes=args.n_eval_episodes,
        eval_freq=args.eval_freq,  # counted in calls of the callback, i.e. vector steps
        best_model_save_path=os.path.join(args.log_dir, "best"),
        log_path=os.path.join(args.log_dir, "eval"),
        deterministic=True,
    )
    checkpoint_callback = CheckpointCallback(
        save_freq=args.save_freq, save_path=os.path.join(args.log_dir, "checkpoints"), name_prefix="qmix"
    )

    model = QMIX("MlpPolicy", train_env, learning_starts=args.learning_starts, seed=args.seed)
    model.learn(total_timesteps=args.total_timesteps, callback=CallbackList([eval_callback, checkpoint_callback]))

    print(f"best mean eval return: {eval_callback.best_mean_reward:.2f}")
    checkpoints = sorted(os.listdir(os.path.join(args.log_dir, "checkpoints")))
    print(f"checkpoints: {checkpoints}")


if __name__ == "__main__":
    main()
