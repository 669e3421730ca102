"""Raw env steps/s of RWARE: rware 2.0 itself (through ``make_ma_vec_env``) against ``VecRware``.

An env step is one step of one warehouse with all robots acting. Actions are uniform random and
drawn up front, so the timings measure the environments, not the sampler. Everything runs in
this process, one measurement after the other, on one thread. The machine may be shared, so
both clocks are printed: wall-clock steps/s and steps per CPU second of this process (what one
core delivers), with the load average before and after.

``--returns`` also plays 20 fixed-seed episodes (seeds ``seed .. seed + 19``, 500 steps) of a
uniform random policy and of ``RwarePlanner`` on both envs and prints the mean team return with
a 95% confidence interval for each, to show the two agree (with the same seeds and actions they
replay the same episodes).

Usage::

    python benchmarks/rware_env_speed.py --seconds 2
    python benchmarks/rware_env_speed.py --returns
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from typing import Any

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from sb3_qmix.envs import make_ma_vec_env  # noqa: E402

_ACTION_BLOCK = 512  # pre-drawn action steps, cycled
ENVS = ("rware-tiny-2ag-v2", "rware-tiny-4ag-v2")


def cpu_info() -> str:
    """:return: the CPU model and torch's CPU capability (when torch is installed)."""
    model = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            model = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), model)
    except OSError:
        pass
    try:
        import torch

        return f"{model}; torch CPU capability {torch.backends.cpu.get_cpu_capability()}"
    except ImportError:
        return model


def load_average() -> str:
    """:return: the 1, 5 and 15 minute load averages and the core count."""
    try:
        one, five, fifteen = os.getloadavg()
    except OSError:
        return "n/a"
    return f"{one:.2f} {five:.2f} {fifteen:.2f} on {os.cpu_count()} cores"


def bench(gym_id: str, n_envs: int, vectorized: bool, seconds: float, seed: int) -> tuple[float, float]:
    """Time random play of one VecEnv.

    :param gym_id: the rware id.
    :param n_envs: envs stepped together.
    :param vectorized: the port (True) or the original through ``DummyVecEnv`` (False).
    :param seconds: measuring time (wall clock).
    :param seed: env and action seed.
    :return: env steps per wall-clock second and per CPU second.
    """
    env = make_ma_vec_env(f"rware:{gym_id}", n_envs=n_envs, seed=seed, vectorized=vectorized)
    env.reset()
    n_agents = env.action_space.shape[0]
    actions = np.random.default_rng(seed).integers(0, 5, (_ACTION_BLOCK, n_envs, n_agents))
    for t in range(20):  # warm-up
        env.step(actions[t])
    calls = 0
    start, cpu_start = time.perf_counter(), time.process_time()
    deadline = start + seconds
    while True:
        env.step(actions[calls % _ACTION_BLOCK])
        calls += 1
        if calls % 8 == 0 and time.perf_counter() >= deadline:
            break
    wall, cpu = time.perf_counter() - start, time.process_time() - cpu_start
    env.close()
    return calls * n_envs / wall, calls * n_envs / max(cpu, 1e-9)


def mean_ci(values: np.ndarray) -> tuple[float, float]:
    """:return: the mean and the half-width of its 95% confidence interval (Student t)."""
    from scipy import stats

    values = np.asarray(values, dtype=np.float64)
    if values.size < 2:
        return float(values.mean()), float("nan")
    half = stats.t.ppf(0.975, values.size - 1) * values.std(ddof=1) / np.sqrt(values.size)
    return float(values.mean()), float(half)


def episode_returns(gym_id: str, vectorized: bool, policy: str, episodes: int, seed: int) -> np.ndarray:
    """Team returns of ``episodes`` fixed-seed episodes, played as one batch of ``episodes`` envs.

    :param gym_id: the rware id.
    :param vectorized: the port or the original.
    :param policy: ``"random"`` (seeded uniform actions) or ``"expert"`` (``RwarePlanner``).
    :param episodes: number of episodes (env ``i`` is seeded ``seed + i``).
    :param seed: first seed.
    :return: ``(episodes,)`` returns.
    """
    from sb3_qmix.planners import RwarePlanner

    env = make_ma_vec_env(f"rware:{gym_id}", n_envs=episodes, seed=seed, vectorized=vectorized)
    return first_episode_returns(env, RwarePlanner() if policy == "expert" else None, n_actions=5, seed=seed)


def first_episode_returns(env: Any, planner: Any, n_actions: int, seed: int) -> np.ndarray:
    """Team return of each env's first episode, driven by ``planner`` (None: uniform random actions); closes ``env``.

    :return: ``(env.num_envs,)`` returns.
    """
    obs: Any = env.reset()
    shape = (env.num_envs, env.action_space.shape[0])
    rng = np.random.default_rng(seed)
    totals, done = np.zeros(env.num_envs), np.zeros(env.num_envs, dtype=bool)
    while not done.all():
        actions = planner.predict(obs)[0] if planner is not None else rng.integers(0, n_actions, shape)
        obs, rewards, dones, _ = env.step(actions)
        totals += np.where(done, 0.0, rewards)
        done |= dones
    env.close()
    return totals


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=2.0, help="measuring time per configuration")
    parser.add_argument("--n-envs", type=int, nargs="+", default=[1, 8, 64, 256], help="batch sizes of the port")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--returns", action="store_true", help="also compare returns over 20 fixed-seed episodes")
    parser.add_argument("--episodes", type=int, default=20, help="episodes per policy and env for --returns")
    args = parser.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")

    print(f"CPU: {cpu_info()}")
    print(f"load average before: {load_average()}")
    print(f"python {platform.python_version()}, numpy {np.__version__}")
    print(f"{'env':<20} {'implementation':<24} {'steps/s (wall)':>15} {'steps/CPU s':>12} {'x original (CPU)':>17}")
    for gym_id in ENVS:
        wall, cpu = bench(gym_id, 1, False, args.seconds, args.seed)
        print(f"{gym_id:<20} {'rware (1 env)':<24} {wall:>15,.0f} {cpu:>12,.0f} {1.0:>17.1f}")
        base = cpu
        for n_envs in args.n_envs:
            p_wall, p_cpu = bench(gym_id, n_envs, True, args.seconds, args.seed)
            print(f"{'':<20} {f'VecRware x {n_envs}':<24} {p_wall:>15,.0f} {p_cpu:>12,.0f} {p_cpu / base:>17.1f}")
    print(f"load average after: {load_average()}")

    if args.returns:
        seeds = f"seeds {args.seed}..{args.seed + args.episodes - 1}"
        print(f"\nteam return over {args.episodes} episodes ({seeds}), mean +- 95% CI")
        for gym_id in ENVS:
            for policy in ("random", "expert"):
                ref = episode_returns(gym_id, False, policy, args.episodes, args.seed)
                port = episode_returns(gym_id, True, policy, args.episodes, args.seed)
                (m1, h1), (m2, h2) = mean_ci(ref), mean_ci(port)
                same = "identical episodes" if np.array_equal(ref, port) else "episodes differ"
                print(f"{gym_id:<20} {policy:<7} rware {m1:6.2f} +- {h1:4.2f}   VecRware {m2:6.2f} +- {h2:4.2f}   ({same})")


if __name__ == "__main__":
    main()
