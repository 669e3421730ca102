"""Train QMIX fast on the vectorised simple_spread: 64 worlds, one update per 8 episodes.

    python examples/fast_preset.py --total-timesteps 5000000    # about -26 after 5-6 minutes on 2 cores

The update-to-data ratio (0.125 updates of 32 episodes per collected episode) is 1/8 of the
default; env steps are cheap on ``VecSimpleSpread``, so trading samples for wall time pays.
With so few updates each one must count: a larger learning rate, decayed over the run, and a
target network held for 80 updates instead of about 10 (docs/results.md, "The fast preset",
``benchmarks/train_speed.py``).
"""

from __future__ import annotations

import argparse
import time

import torch as th
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.utils import LinearSchedule

from sb3_qmix import QMIX, make_ma_vec_env


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--total-timesteps", type=int, default=5_000_000)
    parser.add_argument("--learning-starts", type=int, default=10_000)
    parser.add_argument("--n-eval-episodes", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    th.set_num_threads(1)  # these networks are small: one thread is fastest

    model = QMIX(
        "MlpPolicy",
        "simple_spread_v3",
        n_envs=64,  # VecSimpleSpread worlds stepped together
        train_freq=(25, "step"),  # after every 25-step round of the 64 worlds (64 episodes) ...
        gradient_steps=8,  # ... 8 updates of 32 episodes: 0.125 updates per episode
        learning_rate=LinearSchedule(2e-3, 2e-5, end_fraction=1.0),  # over the whole run; 3e-3 diverges
        target_update_interval=16_000,  # env steps: a hard copy every 80 updates
        exploration_final_eps=0.02,
        learning_starts=args.learning_starts,
        seed=args.seed,
    )
    start = time.perf_counter()
    model.learn(args.total_timesteps)
    seconds = time.perf_counter() - start
    print(f"trained {args.total_timesteps} env steps in {seconds:.0f} s ({args.total_timesteps / seconds:.0f} steps/s)")

    eval_env = make_ma_vec_env("simple_spread_v3", n_envs=1, seed=10_000)  # mpe2 itself
    mean, std = evaluate_policy(model, eval_env, n_eval_episodes=args.n_eval_episodes, deterministic=True)
    print(f"mean team return over {args.n_eval_episodes} episodes: {mean:.1f} +/- {std:.1f}")


if __name__ == "__main__":
    main()
