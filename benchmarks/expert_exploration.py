"""Does expert exploration help? QMIX against QMIX + an A* expert on simple_spread.

    python benchmarks/expert_exploration.py                       # 50k steps, seed 0
    python benchmarks/expert_exploration.py --steps 100000 --seeds 0 1 2 --target-query-rate 0.1

For each seed it trains, on VecSimpleSpread (N=3, 8 envs, QMIX defaults unless ``--set``):

- ``QMIX``: plain QMIX (``ensemble_size=1``; with its own random generators the ensemble does not
  change the main run, so this is also QMIX(ensemble_size=K) without the callback);
- ``QMIX + A*``: ``QMIX(ensemble_size=K)`` with an :class:`~sb3_qmix.ExpertExplorationCallback`
  around :class:`~sb3_qmix.planners.AStarPlanner` (adaptive threshold, ``--target-query-rate``).

Then it prints the evaluation team return of each (greedy, ``--episodes`` episodes, the same
initial states for every policy and seed), the A* planner itself and a uniform-random policy as
references, the expert's query rate, plans and failures, and the training wall time.
"""

from __future__ import annotations

import argparse
import ast
import time

import numpy as np
import torch as th
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_qmix import QMIX, ExpertExplorationCallback
from sb3_qmix.envs import make_ma_vec_env
from sb3_qmix.planners import AStarPlanner


class RandomPolicy:
    """Uniform over available actions, with SB3's ``predict`` signature."""

    def __init__(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        mask = observation["action_mask"].astype(bool)
        return np.where(mask, self.rng.random(mask.shape), -1.0).argmax(-1), state


def evaluate(policy, n_agents: int, episodes: int) -> float:
    # One world seeded once: every policy meets the same initial states (VecSimpleSpread replays mpe2's).
    env = make_ma_vec_env("simple_spread_v3", n_envs=1, seed=10_000, env_kwargs=dict(N=n_agents), vectorized=True)
    mean, _ = evaluate_policy(policy, env, n_eval_episodes=episodes, deterministic=True)
    return float(mean)


def parse_overrides(items: list[str]) -> dict:
    out = {}
    for item in items:
        key, _, value = item.partition("=")
        try:
            out[key] = ast.literal_eval(value)
        except (ValueError, SyntaxError):
            out[key] = value
    return out


def train(
    args: argparse.Namespace, seed: int, expert: bool, overrides: dict
) -> tuple[QMIX, ExpertExplorationCallback | None, float]:
    env = make_ma_vec_env("simple_spread_v3", n_envs=8, seed=seed, env_kwargs=dict(N=args.n_agents), vectorized=True)
    model = QMIX(args.policy, env, seed=seed, ensemble_size=args.ensemble_size if expert else 1, **overrides)
    callback = None
    if expert:
        callback = ExpertExplorationCallback(
            AStarPlanner(),
            uncertainty_threshold="adaptive",
            target_query_rate=args.target_query_rate,
            max_query_fraction=args.max_query_fraction,
            plan_horizon=args.plan_horizon,
            expert_margin=args.expert_margin,
        )
    start = time.perf_counter()
    model.learn(args.steps, callback=callback)
    return model, callback, time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=50_000, help="env steps of training per run")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--policy", default="MlpPolicy")
    parser.add_argument("--n-agents", type=int, default=3)
    parser.add_argument("--episodes", type=int, default=100, help="evaluation episodes")
    parser.add_argument("--ensemble-size", type=int, default=5)
    parser.add_argument("--target-query-rate", type=float, default=0.1)
    parser.add_argument("--max-query-fraction", type=float, default=0.25)
    parser.add_argument("--plan-horizon", type=int, default=1)
    parser.add_argument("--expert-margin", type=float, default=0.0, help="DQfD margin-loss weight (0: off)")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="QMIX keyword overrides")
    args = parser.parse_args()
    th.set_num_threads(args.threads)
    overrides = parse_overrides(args.set)

    rows = []
    for seed in args.seeds:
        for expert in (False, True):
            model, callback, seconds = train(args, seed, expert, overrides)
            ret = evaluate(model, args.n_agents, args.episodes)
            rows.append((seed, "QMIX + A*" if expert else "QMIX", ret, callback, seconds))
            print(f"seed {seed} {'QMIX + A*' if expert else 'QMIX'}: eval return {ret:.1f} ({seconds:.0f} s)", flush=True)
    astar = evaluate(AStarPlanner(), args.n_agents, args.episodes)
    random = evaluate(RandomPolicy(0), args.n_agents, args.episodes)

    print(
        f"\nsimple_spread N={args.n_agents}, VecSimpleSpread x8, {args.policy}, {args.steps} steps per run, "
        f"K={args.ensemble_size}, target_query_rate={args.target_query_rate}, plan_horizon={args.plan_horizon}, "
        f"expert_margin={args.expert_margin}, overrides={overrides}; "
        f"eval: {args.episodes} greedy episodes, same initial states"
    )
    print("| seed | method | eval team return | query rate | plans | failures | train s |")
    print("|---|---|---|---|---|---|---|")
    for seed, name, ret, cb, seconds in rows:
        extra = f"{cb.query_rate:.3f} | {cb.n_plans} | {cb.n_failures}" if cb is not None else "- | - | -"
        print(f"| {seed} | {name} | {ret:.1f} | {extra} | {seconds:.0f} |")
    for name in ("QMIX", "QMIX + A*"):
        returns = [ret for _, n, ret, _, _ in rows if n == name]
        print(f"| mean | {name} | {np.mean(returns):.1f} ± {np.std(returns):.1f} | | | | |")
    print(f"| - | A* planner alone | {astar:.1f} | | | | |")
    print(f"| - | uniform random | {random:.1f} | | | | |")


if __name__ == "__main__":
    main()
