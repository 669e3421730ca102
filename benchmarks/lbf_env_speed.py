"""Raw env steps/s of LBF: lbforaging 2.0 itself (through ``make_ma_vec_env``) against ``VecLbf``.

An env step is one step of one foraging field with all players acting. Actions are uniform
random and drawn up front, so the timings measure the environments (auto-resets included), not
the sampler. Everything runs in this process on one thread (``torch.set_num_threads(1)``), one
measurement after the other, the original at the same ``n_envs`` as the port (a ``DummyVecEnv``
of adapters). The machine may be shared, so both clocks are printed: wall-clock steps/s and
steps per CPU second of this process (what one core delivers), with the load average.

``15x15-4p-5f`` is ``Foraging-15x15-4p-4f-v3`` with ``max_num_food=5``: lbforaging 2.0 registers
1 to 4 foods only.

``--returns`` also plays ``--episodes`` episodes of a uniform random policy and of ``LbfPlanner``
on both (seeds ``seed ..``, one env per episode) and prints the mean team return with a 95%
confidence interval; with the same seeds and actions the two replay the same episodes. The port
is also played on other seeds (``seed + 10000 ..``), an independent sample.

Usage::

    nice -n 19 python benchmarks/lbf_env_speed.py --seconds 1
    nice -n 19 python benchmarks/lbf_env_speed.py --seconds 1 --returns --episodes 50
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

from benchmarks.rware_env_speed import cpu_info, first_episode_returns, load_average, mean_ci  # noqa: E402
from sb3_qmix.envs import make_ma_vec_env  # noqa: E402

_ACTION_BLOCK = 512  # pre-drawn action steps, cycled
#: label -> (gym id, env_kwargs)
ENVS: dict[str, tuple[str, dict[str, Any]]] = {
    "8x8-2p-2f-coop": ("lbforaging:Foraging-8x8-2p-2f-coop-v3", {}),
    "15x15-4p-5f": ("lbforaging:Foraging-15x15-4p-4f-v3", {"max_num_food": 5}),
}


def bench(label: str, n_envs: int, vectorized: bool, seconds: float, seed: int) -> tuple[float, float]:
    """Time random play of one VecEnv.

    :param label: a key of :data:`ENVS`.
    :param n_envs: envs stepped together.
    :param vectorized: the port (True) or the original through ``DummyVecEnv`` (False).
    :param seconds: measuring time (wall clock).
    :param seed: env and action seed.
    :return: env steps per wall-clock second and per CPU second.
    """
    gym_id, kwargs = ENVS[label]
    env = make_ma_vec_env(gym_id, n_envs=n_envs, seed=seed, env_kwargs=kwargs or None, vectorized=vectorized)
    env.reset()
    n_agents = env.action_space.shape[0]
    actions = np.random.default_rng(seed).integers(0, 6, (_ACTION_BLOCK, n_envs, n_agents))
    for t in range(20):  # warm-up
        env.step(actions[t])
    calls = 0
    start, cpu_start = time.perf_counter(), time.process_time()
    deadline = start + seconds
    while True:
        env.step(actions[calls % _ACTION_BLOCK])
        calls += 1
        if calls % 4 == 0 and time.perf_counter() >= deadline:
            break
    wall, cpu = time.perf_counter() - start, time.process_time() - cpu_start
    env.close()
    return calls * n_envs / wall, calls * n_envs / max(cpu, 1e-9)


def episode_returns(label: str, vectorized: bool, policy: str, episodes: int, seed: int) -> np.ndarray:
    """Team returns of ``episodes`` fixed-seed episodes, played as one batch of ``episodes`` envs.

    :param label: a key of :data:`ENVS`.
    :param vectorized: the port or the original.
    :param policy: ``"random"`` (seeded uniform actions) or ``"expert"`` (``LbfPlanner``).
    :param episodes: number of episodes (env ``i`` is seeded ``seed + i``).
    :param seed: first seed.
    :return: ``(episodes,)`` returns.
    """
    from sb3_qmix.planners import LbfPlanner

    gym_id, kwargs = ENVS[label]
    env = make_ma_vec_env(gym_id, n_envs=episodes, seed=seed, env_kwargs=kwargs or None, vectorized=vectorized)
    return first_episode_returns(env, LbfPlanner() if policy == "expert" else None, n_actions=6, seed=seed)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=1.0, help="measuring time per configuration")
    parser.add_argument("--n-envs", type=int, nargs="+", default=[1, 16, 64], help="batch sizes")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--returns", action="store_true", help="also compare returns of random and expert play")
    parser.add_argument("--episodes", type=int, default=50, help="episodes per policy and env for --returns")
    args = parser.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch

    torch.set_num_threads(1)

    print(f"CPU: {cpu_info()}")
    capability = torch.backends.cpu.get_cpu_capability()
    print(f"torch.backends.cpu.get_cpu_capability(): {capability}, threads {torch.get_num_threads()}")
    print(f"load average before: {load_average()}")
    print(f"python {platform.python_version()}, numpy {np.__version__}")
    print(f"{'env':<16} {'n_envs':>6} {'implementation':<16} {'steps/s (wall)':>15} {'steps/CPU s':>12}", end="")
    print(f" {'port / original (CPU)':>22}")
    for label in ENVS:
        for n_envs in args.n_envs:
            o_wall, o_cpu = bench(label, n_envs, False, args.seconds, args.seed)
            p_wall, p_cpu = bench(label, n_envs, True, args.seconds, args.seed)
            print(f"{label:<16} {n_envs:>6} {'lbforaging':<16} {o_wall:>15,.0f} {o_cpu:>12,.0f} {'':>22}")
            print(f"{'':<16} {'':>6} {'VecLbf':<16} {p_wall:>15,.0f} {p_cpu:>12,.0f} {p_cpu / o_cpu:>21.1f}x")
    print(f"load average after: {load_average()}")

    if args.returns:
        e, s = args.episodes, args.seed
        print(f"\nteam return over {e} episodes, mean +- 95% CI (seeds {s}..{s + e - 1}; port also on {s + 10_000}..)")
        for label in ENVS:
            for policy in ("random", "expert"):
                ref = episode_returns(label, False, policy, e, s)
                port = episode_returns(label, True, policy, e, s)
                other = episode_returns(label, True, policy, e, s + 10_000)
                (m1, h1), (m2, h2), (m3, h3) = mean_ci(ref), mean_ci(port), mean_ci(other)
                same = "identical episodes" if np.array_equal(ref, port) else "episodes differ"
                print(f"{label:<16} {policy:<7} lbforaging {m1:6.3f} +- {h1:5.3f}   VecLbf {m2:6.3f} +- {h2:5.3f} "
                      f"({same})   VecLbf, other seeds {m3:6.3f} +- {h3:5.3f}")  # fmt: skip


if __name__ == "__main__":
    main()
