"""CPU cost of one QMIX gradient step of the fast preset, for cheaper variants of the update.

    python benchmarks/update_cost.py                                  # every variant, 3 rounds
    python benchmarks/update_cost.py --variants fp32 bf16 --rounds 5

Each variant is a fast-preset model (MlpPolicy, ``VecSimpleSpread`` x 64) trained for
``--warmup-steps`` env steps so its buffer holds episodes; then, round after round, every
variant times ``--updates`` calls of ``QMIX.train`` on 32-episode batches, one variant after the
other in this process, so a change of machine load hits them alike. Times are CPU time of this
process (a process waiting for a core uses none) and wall time; the table gives each variant's
median over the rounds and its ratio to the first variant. With ``--threads 2`` compare wall
times (CPU time adds up over threads), on an otherwise idle machine. The variants:

- ``fp32``: the preset as it ships;
- ``bf16``: the same update under ``torch.autocast("cpu", dtype=torch.bfloat16)`` (the linear
  layers in bfloat16, on AMX where the CPU has it);
- ``hidden32`` / ``hidden48``: agent networks of width 32 / 48 instead of 64;
- ``mixer16``: a mixer of embedding width 16 and hypernetwork width 32 instead of 32 and 64.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import statistics
import time

import torch as th

from sb3_qmix import QMIX

FAST_SHAPE = dict(n_envs=64, train_freq=(25, "step"), gradient_steps=8, learning_starts=10_000)
VARIANTS = {
    "fp32": {},
    "bf16": {},
    "hidden32": dict(hidden_dim=32),
    "hidden48": dict(hidden_dim=48),
    "mixer16": dict(mixer_embed_dim=16, hypernet_dim=32),
}


def update_ms(model: QMIX, variant: str, updates: int) -> tuple[float, float]:
    """CPU and wall milliseconds per ``QMIX.train`` gradient step of 32 episodes."""
    precision = th.autocast("cpu", dtype=th.bfloat16) if variant == "bf16" else contextlib.nullcontext()
    with precision:
        model.train(2, 32)  # warm-up
        cpu, wall = time.process_time(), time.perf_counter()
        model.train(updates, 32)
    return (time.process_time() - cpu) / updates * 1000, (time.perf_counter() - wall) / updates * 1000


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--updates", type=int, default=40)
    parser.add_argument("--warmup-steps", type=int, default=12_000)
    parser.add_argument("--threads", type=int, default=1, help="torch threads (the benchmarks train with 1)")
    args = parser.parse_args()
    th.set_num_threads(args.threads)

    models = {}
    for variant in args.variants:
        models[variant] = QMIX("MlpPolicy", "simple_spread_v3", seed=0, policy_kwargs=VARIANTS[variant], **FAST_SHAPE)
        models[variant].learn(args.warmup_steps)
    cpu_ms: dict[str, list[float]] = {variant: [] for variant in args.variants}
    wall_ms: dict[str, list[float]] = {variant: [] for variant in args.variants}
    for round_ in range(args.rounds):
        for variant, model in models.items():
            cpu, wall = update_ms(model, variant, args.updates)
            cpu_ms[variant].append(cpu)
            wall_ms[variant].append(wall)
            print(json.dumps(dict(round=round_, variant=variant, cpu_ms=round(cpu, 2), wall_ms=round(wall, 2))), flush=True)

    first_cpu, first_wall = statistics.median(cpu_ms[args.variants[0]]), statistics.median(wall_ms[args.variants[0]])
    print(f"median over {args.rounds} rounds of {args.updates} updates, {args.threads} thread(s)")
    print(f"| variant | CPU ms per update | ratio to {args.variants[0]} | wall ms per update | ratio |")
    print("|---|---|---|---|---|")
    for variant in args.variants:
        cpu, wall = statistics.median(cpu_ms[variant]), statistics.median(wall_ms[variant])
        print(f"| {variant} | {cpu:.2f} | {cpu / first_cpu:.2f} | {wall:.2f} | {wall / first_wall:.2f} |")


if __name__ == "__main__":
    main()
