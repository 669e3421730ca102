"""Paired comparisons of `sb3-qmix benchmark` arms: differences by seed, and data needed to match a baseline.

    python benchmarks/paired.py runs/expert_suite --baseline plain --arms astar random_control
    python benchmarks/paired.py runs/recipe_sweep --baseline plain          # every other arm

Reads ``RUNS/<arm>/seed_<n>/{result.json, eval.csv}`` (what ``sb3-qmix benchmark`` writes). For each
arm it prints the final return (``final_episodes`` greedy episodes) per seed and its mean, the
paired difference against ``--baseline`` over the seeds both have (mean and 95% t-interval),
and, from the evaluation curves, the first step at which the arm's seed-mean curve reaches the
baseline's final mean return ("steps to match"), and the expert's cost per run (mean expert
calls, ``n_queries``, and planner seconds). ``--pairs A:B`` adds more paired differences (A minus
B). ``--gain-share A:B`` prints how much of B's gain over the baseline A keeps,
``mean(A - base) / mean(B - base)`` over the seeds all three share, with a 95% bootstrap interval
over those seeds. Arms with fewer finished seeds are compared on the seeds they share.

    python benchmarks/paired.py runs/lbf_query_efficiency_suite --baseline lbf_qmix \
        --pairs lbf_gate05_std:lbf_gate05_random --gain-share lbf_gate05_std:lbf_qmix_expert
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
            "n_queries": result.get("n_queries"),
            "planner_seconds": result.get("planner_seconds"),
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


def gain_share(
    a: dict[int, dict], b: dict[int, dict], base: dict[int, dict], seed: int = 0
) -> tuple[float, float, float, int]:
    """``mean(a - base) / mean(b - base)`` over the seeds all three share, a 95% bootstrap interval over
    those seeds (10,000 resamples; resamples whose denominator is 0 are dropped), and the seed count."""
    seeds = sorted(set(a) & set(b) & set(base))
    gain_a = np.array([a[s]["final"] - base[s]["final"] for s in seeds])
    gain_b = np.array([b[s]["final"] - base[s]["final"] for s in seeds])
    if not seeds or gain_b.mean() == 0:
        return float("nan"), float("nan"), float("nan"), len(seeds)
    rng = np.random.default_rng(seed)
    picks = rng.integers(0, len(seeds), size=(10_000, len(seeds)))
    num, den = gain_a[picks].mean(axis=1), gain_b[picks].mean(axis=1)
    ratios = num[den != 0] / den[den != 0]
    low, high = np.percentile(ratios, [2.5, 97.5])
    return float(gain_a.mean() / gain_b.mean()), float(low), float(high), len(seeds)


def cost(arm: dict[int, dict]) -> str:
    """Mean expert calls and planner seconds per run, ``-`` where the runs record none."""
    calls = [run["n_queries"] for run in arm.values() if run.get("n_queries") is not None]
    secs = [run["planner_seconds"] for run in arm.values() if run.get("planner_seconds") is not None]
    if not calls:
        return "- | -"
    return f"{np.mean(calls):,.0f} | {np.mean(secs):.1f}" if secs else f"{np.mean(calls):,.0f} | -"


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
    parser.add_argument(
        "--gain-share", nargs="*", default=[], metavar="A:B", help="share of B's gain over the baseline that A keeps"
    )
    args = parser.parse_args()
    data = load(args.runs_dir)
    if args.baseline not in data:
        raise SystemExit(f"no finished runs of the baseline {args.baseline!r} in {args.runs_dir} (have: {sorted(data)})")
    arms = [name for name in (args.arms or data) if name != args.baseline]  # the baseline's row comes first, once
    base = data[args.baseline]
    base_final = float(np.mean([run["final"] for run in base.values()]))
    # one decimal for simple_spread's returns (tens), three for returns within [0, 1] (LBF, RWARE tiny)
    d = 1 if max(abs(arm[s]["final"]) for arm in data.values() for s in arm) >= 1 else 3
    print(f"\n{args.runs_dir}: baseline {args.baseline!r}, final mean {base_final:.{d}f} over {len(base)} seeds\n")
    print(
        f"| arm | seeds | final return per seed | mean | minus {args.baseline} (95% CI) | steps to match "
        "| expert calls per run | planner s per run |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for name in [args.baseline, *arms]:
        arm = data.get(name)
        if not arm:
            print(f"| {name} | 0 | - | - | - | - | - | - |")
            continue
        finals = " / ".join(f"{arm[s]['final']:.{d}f}" for s in sorted(arm))
        mean = np.mean([run["final"] for run in arm.values()])
        diff = "-" if name == args.baseline else "{:+.{d}f} ± {:.{d}f} (n={})".format(*paired(arm, base), d=d)
        match = steps_to_match(arm, base_final)
        steps = "-" if match is None else f"{match:,}"
        print(f"| {name} | {len(arm)} | {finals} | {mean:.{d}f} | {diff} | {steps} | {cost(arm)} |")
    for pair in args.pairs:
        a, b = pair.split(":")
        if a in data and b in data:
            print("\n{} minus {}: {:+.{d}f} ± {:.{d}f} (95% t-interval, n={})".format(a, b, *paired(data[a], data[b]), d=d))
    for pair in args.gain_share:
        a, b = pair.split(":")
        if a in data and b in data:
            share, low, high, n = gain_share(data[a], data[b], base)
            print(f"\n{a} keeps {share:.0%} of {b}'s gain over {args.baseline} (95% bootstrap over seeds "
                  f"{low:.0%} to {high:.0%}, n={n})")  # fmt: skip


if __name__ == "__main__":
    main()
