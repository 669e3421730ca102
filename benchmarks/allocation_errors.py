"""Where a fine-tuned allocator goes wrong: its conflict-state agreement by how clearly the stated facts decide.

``AllocationPrompt(facts=True)`` states, for each conflict (two agents' nearest landmarks
coincide), how much farther the free landmark is for each sharer than its own nearest. The facts
rule keeps the landmark for the sharer with the larger detour; a model that reads the facts must
compare those two numbers. This script bins the conflict states by the *margin*, the larger
stated detour minus the next one (hundredths), and reports per bin how often the adapter, the
facts rule and the adapter-equals-rule agree with the optimal allocation. Errors concentrated at
small margins point at reading the numbers; errors spread evenly point elsewhere.

It reads the held-out records a ``finetune_quality.py --mode allocate`` run wrote into its
output folder (``heldout.jsonl``, ``heldout_starts.jsonl``), so it sees the same states::

    python benchmarks/allocation_errors.py --run runs/alloc_facts_starts40_4000x1_500steps_seed0 \
        --adapter runs/alloc_facts_starts40_4000x1_500steps_seed0/lora-4000 \
        --results benchmarks/results/allocation_errors_facts_starts40_4000x1_seed0.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from finetune_quality import (  # noqa: E402
    allocation_records_obs,
    allocations,
    facts_rule_allocate,
    nearest_conflicts,
    stated_costs,
)

#: margin bins, hundredths: [0, 5), [5, 10), [10, 20), [20, 40), [40, inf)
EDGES = (0, 5, 10, 20, 40)


def conflict_margin(costs: np.ndarray) -> float | None:
    """How clearly the stated facts decide a state's conflict: the largest stated detour minus the next.

    :param costs: the stated distances, shape (n_agents, n_landmarks)
    :return: the margin in the prompt's units, over the conflict whose margin is smallest when
        there are several; None without a conflict (or without a free landmark to detour to)
    """
    from sb3_qmix.planners.allocation import AllocationPrompt

    margins = []
    for fact in AllocationPrompt.conflict_facts(costs):
        if fact is not None and len(fact["extra"]) >= 2:
            top = sorted(fact["extra"].values(), reverse=True)
            margins.append(top[0] - top[1])
    return float(min(margins)) if margins else None


def errors_by_margin(records: list[dict[str, Any]], chosen: np.ndarray, edges: tuple[int, ...] = EDGES) -> list[dict]:
    """Conflict-state agreement of ``chosen`` and of the facts rule, binned by :func:`conflict_margin`.

    :param records: optimal-allocation records (``obs``, ``allocation``)
    :param chosen: the allocator's landmark per agent, shape (n_records, n_agents)
    :return: per bin: its range, the number of conflict states, the share where ``chosen`` is the
        optimal allocation, the facts rule is, and ``chosen`` is the rule's
    """
    obs = allocation_records_obs(records)
    costs, optimal = stated_costs(obs), np.array([r["allocation"] for r in records])
    rule = facts_rule_allocate(obs)
    conflict = nearest_conflicts(records)
    margin = np.array([conflict_margin(c) if k else np.nan for c, k in zip(costs, conflict, strict=True)])
    right, rule_right, as_rule = ((a == b).all(axis=1) for a, b in ((chosen, optimal), (rule, optimal), (chosen, rule)))
    rows = []
    for low, high in zip(edges, (*edges[1:], np.inf), strict=True):
        sel = conflict & (margin >= low) & (margin < high)
        n = int(sel.sum())
        rows.append({
            "margin": [low, None if high == np.inf else high],
            "n": n,
            "agreement": float(right[sel].mean()) if n else None,
            "facts_rule_agreement": float(rule_right[sel].mean()) if n else None,
            "same_as_facts_rule": float(as_rule[sel].mean()) if n else None,
        })  # fmt: skip
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--run", type=Path, required=True, help="a finetune_quality.py allocation run's output folder")
    parser.add_argument("--adapter", type=Path, required=True, help="the LoRA adapter folder to measure")
    parser.add_argument("--decodings", default="sequential,joint")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (1 is fastest for this model on 2 cores)")
    parser.add_argument("--results", type=Path, default=None, help="write the rows here as JSON")
    args = parser.parse_args()

    import torch

    from sb3_qmix.finetune import read_dataset
    from sb3_qmix.planners import LLMPlanner

    torch.set_num_threads(args.threads)
    sets = {name: args.run / f"{name}.jsonl" for name in ("heldout", "heldout_starts")}
    sets = {name: read_dataset(path) for name, path in sets.items() if path.exists()}
    if not sets:
        raise SystemExit(f"no heldout.jsonl in {args.run}. Fix: --run a finetune_quality.py --mode allocate output folder")
    planner = LLMPlanner(adapter=args.adapter, progress=False)
    out: dict[str, Any] = {"adapter": str(args.adapter), "run": str(args.run), "edges": list(EDGES),
                           "cpu_capability": torch.backends.cpu.get_cpu_capability(), "machine": platform.machine(),
                           "threads": args.threads, "rows": {}}  # fmt: skip
    for decoding in args.decodings.split(","):
        planner.decoding = decoding
        for name, records in sets.items():
            start = time.perf_counter()
            rows = errors_by_margin(records, allocations(planner.allocate, records))
            out["rows"][f"{name}/{decoding}"] = rows
            print(f"{name}, {decoding} ({time.perf_counter() - start:.0f} s, {out['cpu_capability']}):", flush=True)
            for r in rows:
                high = "inf" if r["margin"][1] is None else r["margin"][1]
                fmt = [("-" if r[k] is None else f"{r[k]:.3f}") for k in ("agreement", "facts_rule_agreement",
                                                                           "same_as_facts_rule")]  # fmt: skip
                print(f"  margin [{r['margin'][0]}, {high}): n {r['n']:3d}, adapter {fmt[0]}, facts rule {fmt[1]}, "
                      f"adapter = rule {fmt[2]}")  # fmt: skip
    if args.results:
        args.results.parent.mkdir(parents=True, exist_ok=True)
        args.results.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
