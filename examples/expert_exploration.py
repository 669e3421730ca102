"""QMIX with expert exploration: a planner acts where the mixer ensemble is unsure.

    python examples/expert_exploration.py --total-timesteps 200000

``QMIX(..., ensemble_size=5)`` trains five bootstrapped mixers beside the main one; the std of
their ``Q_tot`` at the greedy joint action is the model's uncertainty. The
``ExpertExplorationCallback`` hands the joint action of the most uncertain envs (about
``target_query_rate`` of the steps, with an adaptive threshold) to the planner; those steps are
stored with an expert flag and, with ``expert_margin > 0``, also teach the agents the expert's
actions through a large-margin loss.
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
    parser.add_argument("--target-query-rate", type=float, default=0.1, help="fraction of env steps handed to the expert")
    parser.add_argument("--expert-margin", type=float, default=1.0, help="weight of the large-margin loss (0: off)")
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
    callback = ExpertExplorationCallback(
        planner,
        uncertainty_threshold="adaptive",
        target_query_rate=args.target_query_rate,
        expert_margin=args.expert_margin,
        verbose=1,
    )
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
