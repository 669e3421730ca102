"""QMIX with expert exploration: the recipe of docs/guide/expert.md, at the callback's defaults.

    python examples/expert_exploration.py --total-timesteps 200000

``QMIX(..., ensemble_size=5)`` trains five bootstrapped mixers beside the main one; the std of
their ``Q_tot`` at the greedy joint action is the model's uncertainty. With its defaults the
``ExpertExplorationCallback`` lets the planner play the first 10,000 env steps (instead of random
actions), then hands it the most uncertain envs (about 20% of the steps, adaptive threshold);
expert steps are stored with a flag, a quarter of every minibatch comes from episodes that hold
them, and a large-margin loss teaches the agents the expert's actions.
"""

from __future__ import annotations

import argparse

from stable_baselines3.common.evaluation import evaluate_policy

from sb3_qmix import QMIX, ExpertExplorationCallback
from sb3_qmix.planners import AStarPlanner, HungarianPlanner


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--total-timesteps", type=int, default=200_000)
    parser.add_argument("--learning-starts", type=int, default=1_000)
    parser.add_argument("--planner", choices=["astar", "hungarian"], default="astar")
    parser.add_argument("--ensemble-size", type=int, default=5)
    parser.add_argument("--warmup-steps", type=int, default=None, help="expert-played warm-up (default: 10,000)")
    parser.add_argument("--n-eval-episodes", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    model = QMIX(
        "MlpPolicy",
        "simple_spread_v3",
        ensemble_size=args.ensemble_size,
        learning_starts=args.learning_starts,
        seed=args.seed,
    )
    planner = AStarPlanner() if args.planner == "astar" else HungarianPlanner()
    callback = ExpertExplorationCallback(planner, warmup_steps=args.warmup_steps, verbose=1)
    model.learn(total_timesteps=args.total_timesteps, callback=callback)

    print(
        f"expert queries {callback.n_queries} of {callback.n_steps} env steps (rate {callback.query_rate:.3f}), "
        f"expert transitions {callback.n_expert_steps}, failures {callback.n_failures}"
    )
    env = model.get_env()
    assert env is not None
    uncertainty = model.predict_uncertainty(env.reset())  # (n_envs,), in env reward units
    print(f"ensemble uncertainty at reset: mean {uncertainty.mean():.3f} over {uncertainty.shape[0]} envs")
    # Evaluation never asks the expert: the callback's hook is removed when learn() returns.
    mean_return, std_return = evaluate_policy(model, env, n_eval_episodes=args.n_eval_episodes, deterministic=True)
    print(f"mean team return over {args.n_eval_episodes} episodes: {mean_return:.2f} +/- {std_return:.2f}")


if __name__ == "__main__":
    main()
