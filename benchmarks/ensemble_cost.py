"""What a mixer ensemble costs: QMIX training throughput with ``ensemble_size=K`` against ``K=1``.

    python benchmarks/ensemble_cost.py                          # K=1 vs K=5, 30 chunks of 1000 steps each
    python benchmarks/ensemble_cost.py --sizes 1 3 5 --chunks 40

Trains on VecSimpleSpread (N=3, 8 envs, QMIX defaults, updates included) and measures env steps per
second. The models train in alternating chunks of ``--chunk-steps`` steps (after an untimed warm-up
past ``learning_starts``), so that load from other processes on a shared machine hits every size
alike, and both the wall-clock rate and the rate per CPU second of this process (less sensitive to
that load; one torch thread) are reported, each with its ratio to the first size. A second table
times one forward and
backward pass of the K mixers over a 32-episode minibatch: stacked weights (what
:class:`~sb3_qmix.qmix.ensemble.StackedQMixer` does), a Python loop over K ``QMixer`` modules, and
``torch.func.vmap`` over stacked module states.
"""

from __future__ import annotations

import argparse
import copy
import time

import torch as th
from torch.func import functional_call, stack_module_state, vmap

from sb3_qmix import QMIX
from sb3_qmix.envs import make_ma_vec_env
from sb3_qmix.qmix.ensemble import StackedQMixer


def make_model(k: int, n_agents: int, seed: int) -> QMIX:
    env = make_ma_vec_env("simple_spread_v3", n_envs=8, seed=seed, env_kwargs=dict(N=n_agents), vectorized=True)
    return QMIX("MlpPolicy", env, ensemble_size=k, seed=seed)


def timed_learn(model: QMIX, steps: int) -> tuple[float, float]:
    """:return: wall-clock and process CPU seconds of ``steps`` more env steps of training."""
    wall, cpu = time.perf_counter(), time.process_time()
    model.learn(steps, reset_num_timesteps=False)
    return time.perf_counter() - wall, time.process_time() - cpu


def time_call(fn, repeats: int) -> float:
    for _ in range(5):
        fn()
    start = time.perf_counter()
    for _ in range(repeats):
        fn()
    return (time.perf_counter() - start) / repeats * 1e3


def mixer_micro(k: int, n_agents: int, episodes: int, shared: bool, repeats: int) -> dict[str, float]:
    """Milliseconds per forward + backward of k mixers over ``episodes`` x 25 steps.

    ``shared``: all members read the same episodes; otherwise each member has its own (as in training).
    """
    state_dim = 6 * n_agents * n_agents
    stacked = StackedQMixer(k, n_agents, state_dim)
    mixers = [stacked.member(i) for i in range(k)]
    qs, s = th.randn(k, episodes, 25, n_agents), th.randn(k, episodes, 25, state_dim)
    if shared:
        qs, s = qs[:1].expand_as(qs), s[:1].expand_as(s)
    params, buffers = stack_module_state(mixers)
    base = copy.deepcopy(mixers[0]).to("meta")

    def one_member(p: dict, b: dict, q: th.Tensor, x: th.Tensor) -> th.Tensor:
        return functional_call(base, (p, b), (q, x))

    return {
        "one QMixer": time_call(lambda: mixers[0](qs[0], s[0]).sum().backward(), repeats),
        "stacked": time_call(
            lambda: (stacked(qs[0], s[0]) if shared else stacked.forward_members(qs, s)).sum().backward(), repeats
        ),
        "loop": time_call(lambda: th.stack([m(qs[i], s[i]) for i, m in enumerate(mixers)]).sum().backward(), repeats),
        "vmap": time_call(lambda: vmap(one_member)(params, buffers, qs, s).sum().backward(), repeats),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", type=int, nargs="+", default=[1, 5], help="ensemble sizes; the first is the baseline")
    parser.add_argument("--chunk-steps", type=int, default=1_000, help="env steps per timed chunk")
    parser.add_argument("--chunks", type=int, default=30, help="timed chunks per model")
    parser.add_argument("--n-agents", type=int, default=3)
    parser.add_argument("--micro-repeats", type=int, default=100)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    th.set_num_threads(args.threads)

    models = {k: make_model(k, args.n_agents, seed=0) for k in args.sizes}
    for model in models.values():  # untimed: fills the buffer past learning_starts, warms caches
        model.learn(model.learning_starts + 2_000)
    wall = {k: 0.0 for k in args.sizes}
    cpu = {k: 0.0 for k in args.sizes}
    for _ in range(args.chunks):
        for k, model in models.items():
            dw, dc = timed_learn(model, args.chunk_steps)
            wall[k] += dw
            cpu[k] += dc
    steps = args.chunks * args.chunk_steps
    base = args.sizes[0]
    print(
        f"QMIX MlpPolicy, VecSimpleSpread N={args.n_agents} x8 envs, defaults; {args.chunks} alternating chunks "
        f"of {args.chunk_steps} steps per model ({steps} timed steps each), {args.threads} torch thread(s)"
    )
    print(f"| ensemble_size | env steps/s (wall) | ratio to K={base} | env steps per CPU s | ratio to K={base} |")
    print("|---|---|---|---|---|")
    for k in args.sizes:
        print(
            f"| {k} | {steps / wall[k]:.0f} | {wall[base] / wall[k]:.2f} | {steps / cpu[k]:.0f} | {cpu[base] / cpu[k]:.2f} |"
        )

    print("\nmixer forward + backward, ms per call (K mixers; 'own': each member on its own episodes, as in training)")
    print("| K | episodes per member | one QMixer | stacked | loop over K | vmap |")
    print("|---|---|---|---|---|---|")
    for k in [k for k in args.sizes if k > 1]:
        for episodes, shared in ((32, True), (32 // 8, False)):
            row = mixer_micro(k, args.n_agents, episodes, shared, args.micro_repeats)
            label = f"{episodes} {'shared' if shared else 'own'}"
            print(f"| {k} | {label} | " + " | ".join(f"{v:.2f}" for v in row.values()) + " |")


if __name__ == "__main__":
    main()
