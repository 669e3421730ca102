"""Train QMIX with its defaults on simple_spread and compare it with random and scripted policies.

    python benchmarks/spread.py                         # defaults: AttnPolicy, 200k steps
    python benchmarks/spread.py --policy MlpPolicy --total-timesteps 200000 --set gamma=0.9

Prints, from one run: the evaluation team return (100 episodes, the same seeds for every policy)
of QMIX, a uniform-random policy and the Hungarian-assignment scripted policies; the fraction of
the random-to-scripted gap QMIX closes; and QMIX's training throughput (env steps per second,
updates included) beside the raw step rates of PettingZoo's simple_spread and of VecSimpleSpread.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch as th
from common import parse_overrides
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_qmix import QMIX
from sb3_qmix.envs import VecSimpleSpread, make_ma_vec_env
from sb3_qmix.envs.mpe2_versions import mpe2_module
from sb3_qmix.planners import HungarianPlanner, RandomPlanner

simple_spread = mpe2_module("simple_spread")  # the installed mpe2 line's (v3 in mpe2 1.1, v4 in 1.2)


def raw_pettingzoo_rate(n_agents: int, seconds: float) -> float:
    env = simple_spread.parallel_env(N=n_agents)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        if not env.agents:
            env.reset()
        env.step({agent: int(rng.integers(5)) for agent in env.agents})
        steps += 1
    return steps / (time.perf_counter() - start)


def raw_vectorized_rate(n_agents: int, n_envs: int, seconds: float) -> float:
    env = VecSimpleSpread(n_envs=n_envs, N=n_agents, seed=0)
    env.reset()
    rng = np.random.default_rng(0)
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        env.step(rng.integers(5, size=(n_envs, n_agents)))
        steps += n_envs
    return steps / (time.perf_counter() - start)


def evaluate(policy, n_agents: int, episodes: int) -> tuple[float, float]:
    # One env, seeded once: every policy meets the same 100 initial states.
    env = make_ma_vec_env("simple_spread_v3", n_envs=1, seed=10_000, env_kwargs=dict(N=n_agents))
    mean, std = evaluate_policy(policy, env, n_eval_episodes=episodes, deterministic=True)
    return float(mean), float(std)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy", default="AttnPolicy")
    parser.add_argument("--total-timesteps", type=int, default=200_000)
    parser.add_argument("--n-agents", type=int, default=3)
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--pettingzoo", action="store_true", help="train on PettingZoo envs, not VecSimpleSpread")
    parser.add_argument("--n-envs", type=int, default=None, help="override QMIX's default number of envs")
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="QMIX keyword overrides")
    args = parser.parse_args()
    th.set_num_threads(args.threads)

    kwargs = parse_overrides(args.set)
    if args.n_envs is not None:
        kwargs["n_envs"] = args.n_envs
    env_kwargs = dict(N=args.n_agents, max_cycles=25)
    if args.pettingzoo:
        kwargs["vectorized"] = False
    model = QMIX(args.policy, "simple_spread_v3", env_kwargs=env_kwargs, seed=args.seed, **kwargs)
    start = time.perf_counter()
    model.learn(args.total_timesteps)
    train_seconds = time.perf_counter() - start
    train_rate = args.total_timesteps / train_seconds

    results = {
        "QMIX": evaluate(model, args.n_agents, args.episodes),
        "random": evaluate(RandomPlanner(args.seed), args.n_agents, args.episodes),
        "Hungarian, no velocity lead": evaluate(HungarianPlanner(velocity_lead=False), args.n_agents, args.episodes),
        "Hungarian, velocity lead": evaluate(HungarianPlanner(velocity_lead=True), args.n_agents, args.episodes),
    }
    pz_rate = raw_pettingzoo_rate(args.n_agents, 3.0)
    vec_rate = raw_vectorized_rate(args.n_agents, model.n_envs, 3.0)

    print(
        f"QMIX {args.policy}, simple_spread N={args.n_agents}, {args.total_timesteps} steps, "
        f"n_envs={model.n_envs}, env={'PettingZoo' if args.pettingzoo else 'VecSimpleSpread'}, overrides={kwargs}"
    )
    print(f"| policy | team return (mean ± std, {args.episodes} episodes) |\n|---|---|")
    for name, (mean, std) in results.items():
        print(f"| {name} | {mean:.1f} ± {std:.1f} |")
    random_ret = results["random"][0]
    for name in ("Hungarian, no velocity lead", "Hungarian, velocity lead"):
        gap = (results["QMIX"][0] - random_ret) / (results[name][0] - random_ret)
        print(f"gap closed vs {name}: {100 * gap:.0f}%")
    print(f"training throughput: {train_rate:.0f} env steps/s ({train_seconds:.0f} s wall)")
    print(f"raw PettingZoo simple_spread: {pz_rate:.0f} steps/s -> ratio {train_rate / pz_rate:.2f}")
    print(f"raw VecSimpleSpread x{model.n_envs}: {vec_rate:.0f} steps/s -> ratio {train_rate / vec_rate:.3f}")


if __name__ == "__main__":
    main()
