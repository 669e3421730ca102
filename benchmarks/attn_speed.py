"""AttnPolicy against MlpPolicy training throughput at QMIX's defaults, measured in one run.

    python benchmarks/attn_speed.py                       # 30k env steps per run, 3 rounds
    python benchmarks/attn_speed.py --variants MlpPolicy AttnPolicy AttnPolicy:tokens --rounds 5
    python benchmarks/attn_speed.py --variants AttnPolicy:tokens --rounds 1 --profile   # torch.profiler table

Each variant trains ``QMIX(policy, "simple_spread_v3", seed=0)`` (VecSimpleSpread x 8, every
other argument at its default) for ``--total-timesteps`` env steps, updates included; the
variants run one after the other in this process, and the rounds repeat that, so a change of
machine load hits all variants alike. Throughput is given per wall-clock second and per second
of this process's CPU time: on a shared machine the second is the one that compares code (a
process that waits for a core uses no CPU time). It also times single gradient steps (``QMIX.train``) on
each trained model. Prints per-round figures, the median of each variant and its ratio to the
first variant. ``AttnPolicy:tokens`` is the same network computed over materialised tokens
(``AttnAgent.fold = False``); ``AttnPolicy:compile`` wraps the agent networks in
``torch.compile`` (its compile time counts in the throughput).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

import torch as th

from sb3_qmix import QMIX


def build(variant: str, seed: int) -> QMIX:
    policy, _, option = variant.partition(":")
    model = QMIX(policy, "simple_spread_v3", seed=seed)
    if option == "tokens":
        model.policy.agent_net.fold = model.policy.agent_net_target.fold = False
    elif option == "compile":
        model.policy.agent_net.features = th.compile(model.policy.agent_net.features)  # type: ignore[method-assign]
        model.policy.agent_net_target.features = th.compile(model.policy.agent_net_target.features)  # type: ignore[method-assign]
    elif option:
        raise ValueError(f"Unknown variant option {option!r}: use tokens or compile.")
    return model


def gradient_step_ms(model: QMIX, steps: int) -> float:
    """Median CPU milliseconds of one ``QMIX.train`` gradient step."""
    model.train(2, model.batch_size)  # warm-up
    times = []
    for _ in range(steps):
        start = time.process_time()
        model.train(1, model.batch_size)
        times.append(time.process_time() - start)
    return statistics.median(times) * 1000


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--variants", nargs="+", default=["MlpPolicy", "AttnPolicy"])
    parser.add_argument("--total-timesteps", type=int, default=30_000)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--grad-steps", type=int, default=40, help="gradient steps timed on each trained model")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--profile", action="store_true", help="print torch.profiler's op table of 10 gradient steps")
    args = parser.parse_args()
    th.set_num_threads(args.threads)

    rates: dict[str, list[float]] = {v: [] for v in args.variants}
    cpu_rates: dict[str, list[float]] = {v: [] for v in args.variants}
    step_ms: dict[str, list[float]] = {v: [] for v in args.variants}
    for round_ in range(args.rounds):
        for variant in args.variants:
            start, cpu_start = time.perf_counter(), time.process_time()
            model = build(variant, args.seed)
            model.learn(args.total_timesteps)
            rate = args.total_timesteps / (time.perf_counter() - start)
            cpu_rate = args.total_timesteps / (time.process_time() - cpu_start)
            ms = gradient_step_ms(model, args.grad_steps)
            rates[variant].append(rate)
            cpu_rates[variant].append(cpu_rate)
            step_ms[variant].append(ms)
            if args.profile:
                from torch.profiler import profile

                with profile() as prof:
                    model.train(10, model.batch_size)
                print(variant)
                print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=15))
            row = dict(round=round_, variant=variant, steps_per_s=round(rate), steps_per_cpu_s=round(cpu_rate),
                       grad_step_cpu_ms=round(ms, 2), load=round(os.getloadavg()[0], 2))
            print(json.dumps(row), flush=True)
    base = statistics.median(rates[args.variants[0]])
    cpu_base = statistics.median(cpu_rates[args.variants[0]])
    print(f"median over {args.rounds} rounds, {args.total_timesteps} env steps each, {args.threads} thread(s), "
          f"load average {os.getloadavg()[0]:.2f}")
    first = args.variants[0]
    print(f"| variant | env steps/s, wall | ratio to {first} | env steps per CPU second | ratio to {first} "
          "| CPU ms per gradient step |")
    print("|---|---|---|---|---|---|")
    for variant in args.variants:
        rate, cpu_rate = statistics.median(rates[variant]), statistics.median(cpu_rates[variant])
        print(f"| {variant} | {rate:,.0f} | {rate / base:.2f} | {cpu_rate:,.0f} | {cpu_rate / cpu_base:.2f} "
              f"| {statistics.median(step_ms[variant]):.1f} |")


if __name__ == "__main__":
    main()
