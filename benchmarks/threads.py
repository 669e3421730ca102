"""Should QMIX set torch's thread count? ``learn`` time at torch's default count vs one thread, one process.

    python benchmarks/threads.py                       # AttnPolicy, learn(3000), 3 rounds
    python benchmarks/threads.py --policy RnnPolicy --steps 5000 --rounds 2

The two settings alternate within each round (default first, then 1 thread, on a fresh model
with the same seed each time), so a change in the machine's load hits both alike; each
``learn`` runs on ``QMIX(policy, "simple_spread_v3", seed=0)`` defaults (8 VecSimpleSpread worlds)
after a short warm-up call. Prints each time, the median of each setting, and their ratio.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import torch as th

from sb3_qmix import QMIX


def time_learn(policy: str, steps: int, threads: int) -> float:
    """:return: seconds of ``learn(steps)`` with ``threads`` torch threads (model construction excluded)."""
    th.set_num_threads(threads)
    model = QMIX(policy, "simple_spread_v3", seed=0, learning_starts=500)
    model.learn(100)  # warm-up: first-call costs (allocations, lazy inits) stay out of the clock
    start = time.perf_counter()
    model.learn(steps, reset_num_timesteps=False)
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--policy", default="AttnPolicy", choices=("AttnPolicy", "MlpPolicy", "RnnPolicy"))
    parser.add_argument("--steps", type=int, default=3000, help="env steps timed per learn call")
    parser.add_argument("--rounds", type=int, default=3, help="rounds of (default threads, 1 thread)")
    args = parser.parse_args()
    default = th.get_num_threads()  # what the Python API gets unless the user sets it
    print(f"{args.policy}, learn({args.steps}); os.cpu_count()={os.cpu_count()}, torch default threads={default}")
    times: dict[int, list[float]] = {default: [], 1: []}
    for round_ in range(args.rounds):
        for threads in (default, 1):
            seconds = time_learn(args.policy, args.steps, threads)
            times[threads].append(seconds)
            print(f"round {round_}: {threads:2d} thread(s) {seconds:6.2f} s", flush=True)
    slow, fast = statistics.median(times[default]), statistics.median(times[1])
    print(f"median: {default} threads {slow:.2f} s, 1 thread {fast:.2f} s; ratio default/1 = {slow / fast:.2f}")


if __name__ == "__main__":
    main()
