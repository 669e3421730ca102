"""Evaluate the expert planners on simple_spread with SB3's ``evaluate_policy``.

    python examples/astar_planner.py --n-eval-episodes 20

Planners have an SB3-style ``predict(observation) -> (actions, state)`` over the adapter's
Dict observation, so ``evaluate_policy`` drives them like a trained model. They read positions
from the observations only (through a task adapter), never from the simulator.
"""

from __future__ import annotations

import argparse
import time

from stable_baselines3.common.evaluation import evaluate_policy

from sb3_qmix.envs import make_ma_vec_env
from sb3_qmix.planners import AStarPlanner, HungarianPlanner


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--n-eval-episodes", type=int, default=20)
    parser.add_argument("--n-agents", type=int, default=3, help="N of simple_spread")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    env = make_ma_vec_env("simple_spread_v3", seed=args.seed, env_kwargs=dict(N=args.n_agents))
    planners = {
        "AStarPlanner": AStarPlanner(env),  # the task adapter is looked up from the env's name
        "HungarianPlanner": HungarianPlanner("simple_spread"),
    }
    for name, planner in planners.items():
        env.seed(args.seed)  # same episodes for every planner
        start = time.perf_counter()
        mean_return, std_return = evaluate_policy(planner, env, n_eval_episodes=args.n_eval_episodes)  # type: ignore[arg-type]
        seconds = time.perf_counter() - start
        print(
            f"{name}: mean team return {mean_return:.2f} +/- {std_return:.2f} "
            f"over {args.n_eval_episodes} episodes ({seconds:.1f} s)"
        )


if __name__ == "__main__":
    main()
