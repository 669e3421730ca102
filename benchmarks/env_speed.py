"""Raw joint steps/s: mpe2 ``simple_spread_v3`` (one ParallelEnv) vs ``VecSimpleSpread``.

A joint step is one step of one world with all agents acting. Actions are uniform random and
drawn up front, so the timings measure the environments, not the sampler. Both run in the
same process, one after the other.

Usage::

    python benchmarks/env_speed.py --seconds 3
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from sb3_qmix.envs.vec_simple_spread import VecSimpleSpread  # noqa: E402

_ACTION_BLOCK = 1024  # pre-drawn action steps, cycled


def bench_mpe2(n_agents: int, seconds: float, seed: int) -> float:
    """Time mpe2's own parallel env with random discrete actions.

    :param n_agents: ``N`` of simple_spread.
    :param seconds: measuring time.
    :param seed: reset seed and action seed.
    :return: joint steps per second.
    """
    from sb3_qmix.envs.mpe2_versions import mpe2_module

    simple_spread = mpe2_module("simple_spread")

    env = simple_spread.parallel_env(N=n_agents, continuous_actions=False)
    env.reset(seed=seed)
    agents = list(env.possible_agents)
    actions = np.random.default_rng(seed).integers(0, 5, (_ACTION_BLOCK, n_agents)).tolist()
    for t in range(50):  # warm-up
        env.step(dict(zip(agents, actions[t], strict=True)))
        if not env.agents:
            env.reset()
    steps = 0
    start = time.perf_counter()
    deadline = start + seconds
    while True:
        env.step(dict(zip(agents, actions[steps % _ACTION_BLOCK], strict=True)))
        steps += 1
        if not env.agents:
            env.reset()
        if steps % 64 == 0 and time.perf_counter() >= deadline:
            break
    elapsed = time.perf_counter() - start
    env.close()
    return steps / elapsed


def bench_vec(n_envs: int, n_agents: int, seconds: float, seed: int) -> float:
    """Time ``VecSimpleSpread`` with random discrete actions (auto-resets included).

    :param n_envs: number of batched worlds.
    :param n_agents: ``N`` of simple_spread.
    :param seconds: measuring time.
    :param seed: env seed and action seed.
    :return: joint steps (world-steps) per second.
    """
    env = VecSimpleSpread(n_envs=n_envs, N=n_agents, seed=seed)
    env.reset()
    actions = np.random.default_rng(seed).integers(0, 5, (_ACTION_BLOCK, n_envs, n_agents))
    for t in range(50):  # warm-up
        env.step(actions[t])
    calls = 0
    start = time.perf_counter()
    deadline = start + seconds
    while True:
        env.step(actions[calls % _ACTION_BLOCK])
        calls += 1
        if time.perf_counter() >= deadline:
            break
    elapsed = time.perf_counter() - start
    env.close()
    return calls * n_envs / elapsed


def main() -> None:
    """Parse arguments, run every configuration and print a table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=2.0, help="measuring time per configuration (s)")
    parser.add_argument("--N", type=int, default=3, help="agents (and landmarks) per world")
    parser.add_argument("--n-envs", type=int, nargs="+", default=[1, 8, 64, 256], help="VecSimpleSpread batch sizes")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    if args.seconds <= 0:
        parser.error("--seconds must be positive")

    print(f"simple_spread_v3 N={args.N}, random discrete actions, {args.seconds:g} s each")
    print(f"python {platform.python_version()}, numpy {np.__version__}, {platform.processor() or platform.machine()}")
    base = bench_mpe2(args.N, args.seconds, args.seed)
    print(f"{'env':<28}{'n_envs':>8}{'joint steps/s':>16}{'vs mpe2':>10}")
    print(f"{'mpe2 parallel_env':<28}{1:>8}{base:>16,.0f}{1.0:>9.1f}x")
    for n_envs in args.n_envs:
        rate = bench_vec(n_envs, args.N, args.seconds, args.seed)
        print(f"{'VecSimpleSpread':<28}{n_envs:>8}{rate:>16,.0f}{rate / base:>9.1f}x")


if __name__ == "__main__":
    main()
