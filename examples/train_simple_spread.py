"""Train QMIX with the attention agent on mpe2 simple_spread_v3, evaluate it and save it.

    python examples/train_simple_spread.py --total-timesteps 200000

Defaults follow EPyMARL's QMIX; the tiny budgets the tests use only check that it runs.
"""

from __future__ import annotations

import argparse
import os

from stable_baselines3.common.evaluation import evaluate_policy

from sb3_qmix import QMIX


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--total-timesteps", type=int, default=200_000, help="env steps to train for")
    parser.add_argument("--learning-starts", type=int, default=1_000, help="random steps before learning")
    parser.add_argument("--n-envs", type=int, default=1, help="envs stepped together")
    parser.add_argument("--n-eval-episodes", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--save-path", default="qmix_simple_spread", help="where model.save writes (.zip added)")
    args = parser.parse_args(argv)

    # An env name is built with sb3_qmix.envs.make_ma_vec_env; AttnPolicy reads the entity
    # layout of simple_spread from the env.
    model = QMIX(
        "AttnPolicy",
        "simple_spread_v3",
        n_envs=args.n_envs,
        learning_starts=args.learning_starts,
        seed=args.seed,
        verbose=0,
    )
    model.learn(total_timesteps=args.total_timesteps)

    # Team return: the sum over agents of the per-agent rewards, over one 25-step episode.
    mean_return, std_return = evaluate_policy(
        model, model.get_env(), n_eval_episodes=args.n_eval_episodes, deterministic=True
    )
    print(f"mean team return over {args.n_eval_episodes} episodes: {mean_return:.2f} +/- {std_return:.2f}")

    model.save(args.save_path)
    loaded = QMIX.load(args.save_path, env="simple_spread_v3")
    print(f"saved to {os.path.abspath(args.save_path)}.zip (policy {type(loaded.policy).__name__})")


if __name__ == "__main__":
    main()
