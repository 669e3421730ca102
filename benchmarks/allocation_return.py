"""Team return when an allocator decides which agent serves which landmark and A* moves them.

Every allocator drives the same ``--episodes`` mpe2 simple_spread episodes (N=3, seeds
``--episode-seed`` + k), executed by ``AStarPlanner.plan_assigned`` through
``AllocationExecutor``, so the only difference between rows is the allocation. An allocation is
kept for ``allocate_every`` planner calls (``--every``, e.g. ``1,5,25``: every step, every 5
steps, once per 25-step episode) before the allocator is asked again.

Allocators: A* alone (it allocates with the Hungarian method on the true state every step),
the Hungarian method through the executor (the oracle, at each ``--every``), the base Gemma 3
270M (allocation mode, zero-shot), with ``--rules`` the non-LLM rules of ``finetune_quality.py``
(nearest free landmark in agent order, the rule on the facts prompt's numbers) and each
``--adapter LABEL=PATH`` (a LoRA adapter from
``finetune_planner(mode="allocate")``, e.g. the ones ``finetune_quality.py --mode allocate``
writes). Reported per row: team return (mean ± std over episodes), the paired difference
against A* alone with a 95% t-interval over episodes, and the model queries made.

Usage (the figures in docs/results.md)::

    python benchmarks/allocation_return.py --episodes 50 --every 1,5,25 \
        --adapter 4000=runs/alloc_sweep/lora-4000
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from common import team_returns  # noqa: E402


class ExecutedAllocator:
    """A planner-like object: ``allocate(obs)`` decides, A* executes, held for ``every`` calls."""

    def __init__(self, allocate: Callable[[np.ndarray], np.ndarray], every: int) -> None:
        from sb3_qmix.planners.allocation import AllocationExecutor
        from sb3_qmix.planners.tasks import get_task

        self.executor = AllocationExecutor(get_task("simple_spread"), every)
        self.allocate, self.queries = allocate, 0

    def _ask(self, obs: np.ndarray) -> np.ndarray:
        self.queries += len(obs)
        return self.allocate(obs)

    def predict(self, observation: dict[str, np.ndarray]) -> tuple[np.ndarray, None]:
        obs = np.asarray(observation["obs"])
        mask = np.ones(obs.shape[:2] + (5,), dtype=bool)
        return self.executor.plan(obs, mask, lambda envs: self._ask(obs[envs])), None


def hungarian(obs: np.ndarray) -> np.ndarray:
    """The optimal allocation of the true state (what ``AStarPlanner`` itself uses)."""
    from sb3_qmix.planners.greedy import hungarian_assignment
    from sb3_qmix.planners.tasks import get_task

    view = get_task("simple_spread").parse(obs)
    return hungarian_assignment(view.agent_pos, view.landmark_pos)


def paired(values: list[float], reference: list[float]) -> tuple[float, float]:
    """Mean paired difference and the half-width of its 95% t-interval."""
    from scipy import stats

    diff = np.asarray(values) - np.asarray(reference)
    half = stats.t.ppf(0.975, len(diff) - 1) * diff.std(ddof=1) / np.sqrt(len(diff)) if len(diff) > 1 else float("nan")
    return float(diff.mean()), float(half)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--every", default="1,5,25", help="allocate_every values (planner calls an allocation is kept)")
    parser.add_argument("--adapter", action="append", default=[], help="LABEL=PATH of an allocation-mode LoRA adapter")
    parser.add_argument("--decoding", default="joint", choices=["sequential", "joint"])
    parser.add_argument("--skip-base", action="store_true", help="leave out the base model")
    parser.add_argument("--rules", action="store_true",
                        help="also the non-LLM rules (nearest free landmark; the facts prompt's rule)")  # fmt: skip
    parser.add_argument("--backend", default="auto", choices=["auto", "torch", "llama.cpp"], help="LLMPlanner backend")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--episode-seed", type=int, default=2_000_000)
    parser.add_argument("--results", default=None, help="write the JSON summary here")
    args = parser.parse_args()

    import torch

    from sb3_qmix.planners import AStarPlanner, LLMPlanner

    torch.set_num_threads(args.threads)
    everys = [int(k) for k in args.every.split(",")]
    command = "python benchmarks/allocation_return.py " + " ".join(sys.argv[1:])
    print(f"# {command}\n# {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"torch threads {args.threads}, CPU capability {torch.backends.cpu.get_cpu_capability()}, "
          f"load average {os.getloadavg()[0]:.1f}", flush=True)  # fmt: skip
    rows: dict[str, dict[str, Any]] = {}

    def drive(name: str, planner: Any, queries: Callable[[], int] | None = None) -> None:
        start = time.perf_counter()
        result = team_returns(planner, args.episodes, 3, args.episode_seed)
        result["queries"] = queries() if queries is not None else 0
        result["seconds"] = round(time.perf_counter() - start, 1)
        if rows:
            result["minus_astar"] = paired(result["per_episode"], rows["A* alone"]["per_episode"])
        rows[name] = result
        diff = result.get("minus_astar")
        extra = "" if diff is None else f", minus A* {diff[0]:+.2f} ± {diff[1]:.2f}"
        print(f"  {name}: {result['mean']:.2f} ± {result['std']:.2f}{extra}, {result['queries']} queries, "
              f"{result['seconds']} s", flush=True)  # fmt: skip

    drive("A* alone", AStarPlanner())
    for k in everys:
        oracle = ExecutedAllocator(hungarian, k)
        drive(f"Hungarian (true state), every {k}", oracle, lambda o=oracle: o.queries)
    if args.rules:
        from finetune_quality import allocation_references

        rules = allocation_references(seed=0)
        for name in ("nearest free landmark, agents in order", "rule on the conflict facts (facts prompt)"):
            for k in everys:
                rule = ExecutedAllocator(rules[name], k)
                drive(f"{name}, every {k}", rule, lambda r=rule: r.queries)
    models: list[tuple[str, Any]] = [] if args.skip_base else [("base Gemma 3 270M", {})]
    models += [(f"fine-tuned on {label}", {"adapter": path}) for label, path in (a.split("=", 1) for a in args.adapter)]
    for label, kwargs in models:
        llm = LLMPlanner(mode="allocate", decoding=args.decoding, seed=0, progress=False, backend=args.backend, **kwargs)
        print(f"# {label}: backend {llm.backend}", flush=True)
        for k in everys:
            allocator = ExecutedAllocator(llm.allocate, k)
            drive(f"{label} ({args.decoding}), every {k}", allocator, lambda a=allocator: a.queries)
        del llm
    if args.results:
        Path(args.results).parent.mkdir(parents=True, exist_ok=True)
        Path(args.results).write_text(json.dumps({"command": command, "rows": rows}, indent=2))
    print(f"\n| allocator + A* ({args.episodes} episodes) | team return | minus A* alone (95% CI) | model queries |")
    print("|---|---|---|---|")
    for name, r in rows.items():
        diff = r.get("minus_astar")
        cell = "-" if diff is None else f"{diff[0]:+.2f} ± {diff[1]:.2f}"
        print(f"| {name} | {r['mean']:.1f} ± {r['std']:.1f} | {cell} | {r['queries']} |")


if __name__ == "__main__":
    main()
