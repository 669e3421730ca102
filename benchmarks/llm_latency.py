"""Latency of one joint LLM-planner query, and how often answers are invalid.

Measures ``LLMPlanner.predict`` on one simple_spread world (``--n-agents``, default 3) with the
default model (Gemma 3 270M from PyPI; converted into the cache on first use), over states
visited by random play. Reports, per variant:

* median and 90th-percentile wall time of one query, and its median CPU time (process time;
  with one thread it is what the query costs without other processes competing for the cores),
* the per-step prompt size (tokens run per query: state and one cue per agent),
* the invalid-answer rate of the constrained path (decoded answer text parsed back against
  the mask; 0 by construction) and, with ``--unconstrained N``, of plain greedy generation
  parsed with the same strict parser.

Variants: the planner as shipped (prefix cache, tree batch, head rows of the action tokens
only), without the prefix cache, and in float32.

Usage::

    nice -n 10 python benchmarks/llm_latency.py --threads 2 --queries 30 --unconstrained 10

With ``--sweep``: the median query latency of both modes at N = 3, 5 and 8 (``--sweep-n``), the
actions mode at both prompt resolutions (``--sweep-scales``; tenths and hundredths) and the
allocation mode's A* step that executes the allocation, in one table::

    nice -n 10 python benchmarks/llm_latency.py --sweep --threads 2 --queries 20

With ``--backends``: the allocation query of both backends (``LLMPlanner(backend="torch")``,
float32, and ``backend="llama.cpp"`` on the GGUF file itself) at N = 3 and 8 (``--sizes``), one
thread, and on ``--agreement`` held-out states how often the two backends give the same
allocation, and each one's agreement with the optimal allocation beside the rule "nearest free
landmark"; ``--adapter DIR`` repeats the agreement for a fine-tuned adapter on both backends.
Every figure is printed with its backend and the instruction set it ran with (torch's ATen
capability, llama.cpp's build flags)::

    ATEN_CPU_CAPABILITY=avx2 MKL_ENABLE_INSTRUCTIONS=AVX2 ONEDNN_MAX_CPU_ISA=AVX2 \
        nice -n 10 python benchmarks/llm_latency.py --backends torch,llama.cpp --threads 1 --agreement 300

Figures and the commands that produced them are in docs/results.md.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def observations(n_agents: int, n: int, seed: int) -> list[dict[str, np.ndarray]]:
    """Observations of simple_spread under random play (velocities are non-zero)."""
    from sb3_qmix.envs.mpe2_versions import mpe2_module

    simple_spread = mpe2_module("simple_spread")

    from sb3_qmix.envs import ParallelEnvAdapter

    env = ParallelEnvAdapter(simple_spread.parallel_env(N=n_agents, max_cycles=25))
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    out: list[dict[str, np.ndarray]] = []
    while len(out) < n:
        out.append(obs)
        obs, _, terminated, truncated, _ = env.step(rng.integers(0, 5, n_agents))
        if terminated or truncated:
            obs, _ = env.reset(seed=int(rng.integers(1 << 30)))
    return out


def time_queries(planner: object, batch: list[dict[str, np.ndarray]], warmup: int) -> dict[str, float]:
    """Median / p90 wall and median CPU milliseconds of ``planner.predict`` per observation."""
    walls, cpus = [], []
    for i, obs in enumerate(batch):
        wall, cpu = time.perf_counter(), time.process_time()
        planner.predict(obs)  # type: ignore[attr-defined]
        if i >= warmup:
            walls.append(time.perf_counter() - wall)
            cpus.append(time.process_time() - cpu)
    return {
        "median_ms": 1000 * float(np.median(walls)),
        "p90_ms": 1000 * float(np.percentile(walls, 90)),
        "cpu_median_ms": 1000 * float(np.median(cpus)),
    }


def sweep(args: argparse.Namespace) -> None:
    """Median query latency per mode, number of agents and (actions mode) prompt resolution."""
    import torch

    from sb3_qmix.planners import AStarPlanner, LLMPlanner, PlanningPrompt
    from sb3_qmix.planners.allocation import AllocationPrompt

    torch.set_num_threads(args.threads)
    load = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
    print(f"# LLMPlanner query latency sweep, {args.queries} queries per row, torch threads={args.threads}")
    print(f"# {platform.processor() or platform.machine()}, {os.cpu_count()} cores, load average {load[0]:.1f} at start")
    print(f"# command: python benchmarks/llm_latency.py {' '.join(sys.argv[1:])}")
    base = LLMPlanner(seed=args.seed, progress=False, backend="torch")
    rows = []
    for n in (int(x) for x in args.sweep_n.split(",")):
        batch = observations(n, args.warmup + args.queries, args.seed)
        modes = args.sweep_modes.split(",")
        variants: list[tuple[str, object]] = [
            (f"actions, 1/{float(scale):g}", PlanningPrompt(scale=float(scale))) for scale in args.sweep_scales.split(",")
        ] if "actions" in modes else []  # fmt: skip
        if "allocate" in modes:
            variants.append(("allocate", AllocationPrompt()))
        for name, prompt in variants:
            planner = LLMPlanner(base.model, base.tokenizer, prompt=prompt, seed=args.seed)
            prefix, state = planner.prompt_ids(planner.prompts_for(batch[0]["obs"][None])[0])
            run = len(state) + sum(len(c) for c in planner.cue_ids(n))
            # in allocation mode the query is the model's allocation; A* is timed on its own row
            query = _Query(lambda obs, p=planner: p.allocate(obs["obs"][None])) if planner.mode == "allocate" else planner
            timing = time_queries(query, batch, args.warmup)
            rows.append((n, name, len(prefix), run, timing))
            print(f"  N={n} {name:<16} median {timing['median_ms']:.0f} ms, CPU {timing['cpu_median_ms']:.0f} ms, "
                  f"{run} tokens run", flush=True)  # fmt: skip
        timing = time_queries(AStarPlanner(), batch, args.warmup)
        rows.append((n, "A* step (executes)", 0, 0, timing))
    print(f"\n{'N':>2} {'variant':<20} {'prefix':>6} {'run':>5} {'median ms':>10} {'p90 ms':>8} {'CPU ms':>8}")
    for n, name, prefix_len, run, t in rows:
        ms = f"{t['median_ms']:10.0f} {t['p90_ms']:8.0f} {t['cpu_median_ms']:8.0f}"
        print(f"{n:>2} {name:<20} {prefix_len:>6} {run:>5} {ms}")
    print("(prefix = cached instruction tokens, run = state + cue tokens run per query; CPU ms = process time)")
    print(f"(backend torch: {cpu_label('torch')})")


def cpu_label(backend: str) -> str:
    """The instruction set a backend's figures stand for.

    :param backend: ``"torch"`` or ``"llama.cpp"``
    :return: e.g. ``"torch ATen AVX2, MKL AVX2, oneDNN AVX2"`` or ``"llama.cpp AVX2 (+FMA F16C; no AVX-512, no AMX)"``
    """
    if backend == "torch":
        import torch

        caps = [f"torch ATen {torch.backends.cpu.get_cpu_capability()}"]
        for name, var in (("MKL", "MKL_ENABLE_INSTRUCTIONS"), ("oneDNN", "ONEDNN_MAX_CPU_ISA")):
            caps.append(f"{name} {os.environ.get(var, 'best available')}")
        return ", ".join(caps)
    from sb3_qmix.planners.llm_llamacpp import system_info

    info = system_info()
    on = {part.split("=")[0].strip() for part in info.replace("|", "\n").splitlines() if part.strip().endswith("= 1")}
    top = next((isa for isa in ("AMX_INT8", "AVX512", "AVX2", "AVX") if isa in on), "no AVX")
    extras = " ".join(x for x in ("FMA", "F16C", "BMI2", "AVX_VNNI") if x in on)
    missing = [name for isa, name in (("AVX512", "AVX-512"), ("AMX_INT8", "AMX")) if isa not in on]
    return f"llama.cpp {top} (+{extras}" + (f"; no {', no '.join(missing)})" if missing else ")")


def cpu_model() -> str:
    """:return: the CPU's model name and whether it has AVX-512 / AMX (what a build may leave unused)"""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return platform.processor() or platform.machine()
    name = next((ln.split(":", 1)[1].strip() for ln in text.splitlines() if ln.startswith("model name")), "?")
    flags = next((ln.split(":", 1)[1].split() for ln in text.splitlines() if ln.startswith("flags")), [])
    has = [f for f in ("avx2", "avx512f", "amx_tile") if f in flags]
    return f"{name}, {os.cpu_count()} cores, CPU flags {' '.join(has)}"


def held_out_states(n_agents: int, n: int, seed: int) -> np.ndarray:
    """``n`` simple_spread states, each from its own episode (reset seed ``seed + i``), after 0-10 random steps.

    :return: observations, shape (n, n_agents, obs_dim)
    """
    from sb3_qmix.envs import ParallelEnvAdapter
    from sb3_qmix.envs.mpe2_versions import mpe2_module

    env = ParallelEnvAdapter(mpe2_module("simple_spread").parallel_env(N=n_agents, max_cycles=25))
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        obs, _ = env.reset(seed=seed + i)
        for _ in range(int(rng.integers(0, 11))):
            obs, *_ = env.step(rng.integers(0, 5, n_agents))
        out.append(obs["obs"])
    return np.stack(out)


def allocation_scores(chosen: np.ndarray, states: np.ndarray) -> dict[str, float]:
    """Per-agent agreement of allocations with the optimum (Hungarian on the prompt's numbers), split by conflicts."""
    from scipy.optimize import linear_sum_assignment

    from sb3_qmix.planners.allocation import AllocationPrompt
    from sb3_qmix.planners.tasks import get_task

    view, prompt = get_task("simple_spread").parse(states), AllocationPrompt()
    costs = np.stack([prompt.costs(view, e) for e in range(view.n_envs)])
    optimal = np.stack([linear_sum_assignment(c)[1] for c in costs])
    conflict = np.array([len(set(row)) < len(row) for row in costs.argmin(-1).tolist()])
    right = chosen == optimal
    return {
        "agent": float(right.mean()),
        "conflict_agent": float(right[conflict].mean()) if conflict.any() else float("nan"),
        "other_agent": float(right[~conflict].mean()) if (~conflict).any() else float("nan"),
        "conflict_share": float(conflict.mean()),
    }


def rule_allocation(states: np.ndarray) -> np.ndarray:
    """The no-LLM rule: agents in order, each takes its nearest landmark not yet taken."""
    from sb3_qmix.planners.allocation import AllocationPrompt, decode_allocation
    from sb3_qmix.planners.tasks import get_task

    view, prompt = get_task("simple_spread").parse(states), AllocationPrompt()
    return decode_allocation(-np.stack([prompt.costs(view, e) for e in range(view.n_envs)]).astype(float), "sequential")


def backends_main(args: argparse.Namespace) -> None:
    """Allocation latency and agreement of the torch and llama.cpp backends (see the module docstring)."""
    import torch

    from sb3_qmix.planners import LLMPlanner

    torch.set_num_threads(args.threads)
    backends = args.backends.split(",")
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"# LLMPlanner(mode='allocate') backends, {args.queries} timed queries per row, {args.threads} thread(s)")
    print(f"# {cpu_model()}, load average {load:.1f} at start")
    print(f"# command: python benchmarks/llm_latency.py {' '.join(sys.argv[1:])}")
    labels = {b: cpu_label(b) for b in backends}
    for b in backends:
        print(f"# {b}: {labels[b]}")

    def make(backend: str, adapter: str | None = None) -> LLMPlanner:
        kwargs = {"dtype": args.torch_dtype} if backend == "torch" else {"n_threads": args.threads}
        return LLMPlanner(mode="allocate", backend=backend, adapter=adapter, seed=args.seed, progress=False, **kwargs)

    planners = {b: make(b) for b in backends}
    rows = []
    for n in (int(x) for x in args.sizes.split(",")) if args.queries else ():
        batch = observations(n, args.warmup + args.queries, args.seed)
        for b, planner in planners.items():
            timing = time_queries(_Query(lambda obs, p=planner: p.allocate(obs["obs"][None])), batch, args.warmup)
            rows.append((n, b, timing))
            print(f"  N={n} {b:<9} median {timing['median_ms']:.0f} ms, CPU {timing['cpu_median_ms']:.0f} ms [{labels[b]}]",
                  flush=True)  # fmt: skip
    if rows:
        print(f"\n{'N':>2} {'backend':<10} {'median ms':>10} {'p90 ms':>8} {'CPU ms':>8}  instruction set")
    for n, b, t in rows:
        print(f"{n:>2} {b:<10} {t['median_ms']:10.0f} {t['p90_ms']:8.0f} {t['cpu_median_ms']:8.0f}  {labels[b]}")
    if not args.agreement:
        return
    n = int(args.sizes.split(",")[0])
    states = held_out_states(n, args.agreement, args.heldout_seed)
    rule = allocation_scores(rule_allocation(states), states)
    print(f"\n# agreement on {len(states)} held-out states, N={n} (reset seeds {args.heldout_seed}.."
          f"{args.heldout_seed + len(states) - 1}; {rule['conflict_share']:.0%} conflict states)")  # fmt: skip
    print(f"rule 'nearest free landmark': {rule['agent']:.1%} of agents optimal (conflicts {rule['conflict_agent']:.1%}, "
          f"others {rule['other_agent']:.1%})")  # fmt: skip
    variants = ([] if args.skip_base_agreement else [("base", None)]) + ([("adapter", args.adapter)] if args.adapter else [])
    for name, adapter in variants:
        answers = {}
        for b in backends:
            planner = planners[b] if adapter is None else make(b, adapter)
            answers[b] = np.concatenate([planner.allocate(states[i : i + 25]) for i in range(0, len(states), 25)])
            score = allocation_scores(answers[b], states)
            print(f"{name:<8} {b:<9} {score['agent']:.1%} of agents optimal (conflicts {score['conflict_agent']:.1%}, "
                  f"others {score['other_agent']:.1%}) [{labels[b]}]", flush=True)  # fmt: skip
        if len(answers) == 2:
            a, c = answers.values()
            same = (a == c).all(axis=1)
            print(f"{name:<8} backends agree on {same.mean():.1%} of states ({int(same.sum())}/{len(same)}), "
                  f"{(a == c).mean():.1%} of agents", flush=True)  # fmt: skip


class _Query:
    """Wraps a callable as an object with ``predict`` (what ``time_queries`` times)."""

    def __init__(self, fn: object) -> None:
        self.predict = fn


def _parse_args() -> argparse.Namespace:
    """:return: the command line."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sweep", action="store_true", help="both modes at N = --sweep-n (see the module docstring)")
    parser.add_argument("--sweep-n", default="3,5,8")
    parser.add_argument("--sweep-scales", default="10,100", help="actions-mode prompt resolutions in the sweep")
    parser.add_argument("--sweep-modes", default="actions,allocate", help="modes in the sweep")
    parser.add_argument("--n-agents", type=int, default=3)
    parser.add_argument(
        "--queries", type=int, default=30, help="timed queries per variant (after warm-up; --backends: 0 skips)"
    )
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2, help="torch threads (the target machine has 2 cores)")
    parser.add_argument("--unconstrained", type=int, default=0, help="states answered by plain generation too")
    parser.add_argument("--variants", default="shipped,no-prefix-cache,float32")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--backends", default=None, help="compare backends, e.g. 'torch,llama.cpp' (see the docstring)")
    parser.add_argument("--sizes", default="3,8", help="--backends: numbers of agents timed")
    parser.add_argument("--agreement", type=int, default=300, help="--backends: held-out states compared (0: none)")
    parser.add_argument("--heldout-seed", type=int, default=900_000, help="--backends: first reset seed of those states")
    parser.add_argument("--adapter", default=None, help="--backends: a fine-tuned allocation adapter compared too")
    parser.add_argument("--torch-dtype", default="float32", help="--backends: the torch backend's dtype")
    parser.add_argument("--skip-base-agreement", action="store_true", help="--backends: only the adapter's agreement")
    return parser.parse_args()


def main() -> None:
    args = _parse_args()
    if args.backends:
        backends_main(args)
        return
    if args.sweep:
        sweep(args)
        return
    variants_main(args)


def variants_main(args: argparse.Namespace) -> None:
    """Latency and invalid-answer rate of the ``--variants`` of the planner (see the module docstring)."""
    import torch

    from sb3_qmix.planners import LLMPlanner

    torch.set_num_threads(args.threads)
    batch = observations(args.n_agents, args.warmup + args.queries, args.seed)
    load_avg = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"# LLMPlanner latency, N={args.n_agents}, {args.queries} queries, torch threads={args.threads}")
    print(f"# {platform.processor() or platform.machine()}, {os.cpu_count()} cores, load average {load_avg:.1f} at start")
    print(f"# command: python benchmarks/llm_latency.py {' '.join(sys.argv[1:])}")

    start = time.perf_counter()
    shipped = LLMPlanner(seed=args.seed, progress=False, backend="torch")
    print(f"model load (from cache) {time.perf_counter() - start:.1f} s, dtype {shipped.dtype}, device {shipped.device}")
    prefix, state = shipped.prompt_ids(shipped.prompts_for(batch[0]["obs"][None])[0])
    cues = sum(len(c) for c in shipped.cue_ids(args.n_agents))
    run = len(state) + cues
    print(f"prompt tokens: {len(prefix)} fixed (cached) + {len(state)} state + {cues} cues = {run} run per query")

    rows = _time_variants(args, shipped, batch)
    _print_variants(rows)
    if args.unconstrained:
        _unconstrained_generation(args, shipped, batch)


def _time_variants(args: argparse.Namespace, shipped: Any, batch: list[dict[str, np.ndarray]]) -> list[tuple]:
    """Time each ``--variants`` planner; :return: rows of variant, dtype, timing and invalid-answer rate."""
    from sb3_qmix.planners import LLMPlanner

    rows = []
    for variant in args.variants.split(","):
        if variant == "shipped":
            planner = shipped
        elif variant == "no-prefix-cache":
            planner, planner.use_prefix_cache = shipped, False
        elif variant == "float32":
            shipped.use_prefix_cache = True
            planner = LLMPlanner(shipped.model.float(), shipped.tokenizer, seed=args.seed)
        else:
            raise SystemExit(f"unknown variant {variant!r}")
        planner.stats.update(queries=0, answers=0, decisions=0, invalid=0)
        timing = time_queries(planner, batch, args.warmup)
        rows.append((variant, str(planner.dtype).replace("torch.", ""), timing, planner.invalid_rate))
        print(f"  {variant:<16} done", flush=True)
        if variant == "no-prefix-cache":
            shipped.use_prefix_cache = True
    return rows


def _print_variants(rows: list[tuple]) -> None:
    """The table of :func:`_time_variants`' rows."""
    print(f"# backend torch: {cpu_label('torch')}")
    print(f"\n{'variant':<16} {'dtype':<9} {'median ms':>10} {'p90 ms':>8} {'CPU ms':>8} {'invalid':>8}")
    for variant, dtype, t, invalid in rows:
        print(f"{variant:<16} {dtype:<9} {t['median_ms']:10.0f} {t['p90_ms']:8.0f} {t['cpu_median_ms']:8.0f} {invalid:8.1%}")
    print("(CPU ms = process time; wall exceeds it when other processes share the cores)")


def _unconstrained_generation(args: argparse.Namespace, shipped: Any, batch: list[dict[str, np.ndarray]]) -> None:
    """How often plain greedy generation answers invalidly on the first ``--unconstrained`` states, and its time."""
    from sb3_qmix.planners import LLMPlanner, PlannerError

    planner = LLMPlanner(shipped.model, shipped.tokenizer, seed=args.seed)  # the float32 weights now
    invalid, t0 = 0, time.perf_counter()
    for obs in batch[: args.unconstrained]:
        text = planner.generate(obs, max_new_tokens=8 * args.n_agents)[0]
        try:
            planner.prompt.parse_answer(text, args.n_agents, obs["action_mask"])
        except PlannerError:
            invalid += 1
    seconds = (time.perf_counter() - t0) / args.unconstrained
    print(f"\nunconstrained greedy generation: {invalid}/{args.unconstrained} invalid answers "
          f"({invalid / args.unconstrained:.0%}), {seconds:.1f} s per answer; e.g. {text!r}")  # fmt: skip


if __name__ == "__main__":
    main()
