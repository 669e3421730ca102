"""Paired comparisons of `sb3-qmix benchmark` arms: differences by seed, and data needed to match a baseline.

    python benchmarks/paired.py runs/expert_suite --baseline plain --arms astar random_control
    python benchmarks/paired.py runs/recipe_sweep --baseline plain          # every other arm

Reads ``RUNS/<arm>/seed_<n>/{result.json, eval.csv}`` (what ``sb3-qmix benchmark`` writes). For each
arm it prints the final return (``final_episodes`` greedy episodes) per seed and its mean, the
paired difference against ``--baseline`` over the seeds both have (mean and 95% t-interval),
and, from the evaluation curves, the first step at which the arm's seed-mean curve reaches the
baseline's final mean return ("steps to match"). ``--pairs A:B`` adds more paired differences
(A minus B). Arms with fewer finished seeds are compared on the seeds they share.
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

import numpy as np
from scipy import stats


def load(runs_dir: Path) -> dict[str, dict[int, dict]]:
    """``arm -> seed -> {"final": float, "steps": array, "curve": array}`` for finished runs."""
    arms: dict[str, dict[int, dict]] = {}
    for result_file in sorted(runs_dir.glob("*/seed_*/result.json")):
        result = json.loads(result_file.read_text())
        with open(result_file.parent / "eval.csv") as f:
            rows = list(csv.DictReader(f))
        arms.setdefault(result["experiment"], {})[int(result["seed"])] = {
            "final": float(result["final_return"]),
            "steps": np.array([int(r["timesteps"]) for r in rows]),
            "curve": np.array([float(r["mean_return"]) for r in rows]),
            "query_rate": result.get("query_rate"),
        }
    return arms


def paired(a: dict[int, dict], b: dict[int, dict]) -> tuple[float, float, int]:
    """Mean and 95% t half-width of ``a - b`` over shared seeds, and their count."""
    seeds = sorted(set(a) & set(b))
    diffs = np.array([a[s]["final"] - b[s]["final"] for s in seeds])
    if len(diffs) < 2:
        return float(diffs.mean()) if len(diffs) else float("nan"), float("nan"), len(diffs)
    half = stats.t.ppf(0.975, len(diffs) - 1) * diffs.std(ddof=1) / np.sqrt(len(diffs))
    return float(diffs.mean()), float(half), len(diffs)


def steps_to_match(arm: dict[int, dict], target: float) -> int | None:
    """First evaluation step where the arm's seed-mean curve reaches ``target`` (None: never)."""
    n = min(len(run["curve"]) for run in arm.values())
    steps = next(iter(arm.values()))["steps"][:n]
    mean = np.mean([run["curve"][:n] for run in arm.values()], axis=0)
    hit = np.flatnonzero(mean >= target)
    return int(steps[hit[0]]) if hit.size else None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("runs_dir", type=Path)
    parser.add_argument("--baseline", default="plain")
    parser.add_argument("--arms", nargs="+", default=None, help="arms to compare (default: all)")
    parser.add_argument("--pairs", nargs="*", default=[], metavar="A:B", help="extra paired differences A - B")
    args = parser.parse_args()
    data = load(args.runs_dir)
    if args.baseline not in data:
        raise SystemExit(f"no finished runs of the baseline {args.baseline!r} in {args.runs_dir} (have: {sorted(data)})")
    arms = args.arms or [name for name in data if name != args.baseline]
    base = data[args.baseline]
    base_final = float(np.mean([run["final"] for run in base.values()]))
    # one decimal for simple_spread's returns (tens), three for returns within [0, 1] (LBF, RWARE tiny)
    d = 1 if max(abs(arm[s]["final"]) for arm in data.values() for s in arm) >= 1 else 3
    print(f"\n{args.runs_dir}: baseline {args.baseline!r}, final mean {base_final:.{d}f} over {len(base)} seeds\n")
    print(f"| arm | seeds | final return per seed | mean | minus {args.baseline} (95% CI) | steps to match |")
    print("|---|---|---|---|---|---|")
    for name in [args.baseline, *arms]:
        arm = data.get(name)
        if not arm:
            print(f"| {name} | 0 | - | - | - | - |")
            continue
        finals = " / ".join(f"{arm[s]['final']:.{d}f}" for s in sorted(arm))
        mean = np.mean([run["final"] for run in arm.values()])
        diff = "-" if name == args.baseline else "{:+.{d}f} ± {:.{d}f} (n={})".format(*paired(arm, base), d=d)
        match = steps_to_match(arm, base_final)
        print(f"| {name} | {len(arm)} | {finals} | {mean:.{d}f} | {diff} | {'-' if match is None else f'{match:,}'} |")
    for pair in args.pairs:
        a, b = pair.split(":")
        if a in data and b in data:
            print("\n{} minus {}: {:+.{d}f} ± {:.{d}f} (95% t-interval, n={})".format(a, b, *paired(data[a], data[b]), d=d))


if __name__ == "__main__":
    main()
