"""RWARE and LBF as they come: plain QMIX, QMIX + the grid expert, and the random-planner control.

Runs the shipped suite ``examples/configs/real_envs_suite.yaml`` (its configs name every
argument) through the experiment runner, at the budget given here instead of the configs'
targets (1M steps for RWARE, 2M for LBF), one run after another in this process with one torch
thread, then prints per run the greedy team return over the final evaluation episodes (100 for
LBF, 20 for RWARE, fixed seeds), the last point of the evaluation curve, the share of env steps
the expert acted, and training speed. Finished runs are reused (delete the runs dir to rerun).

Usage::

    python benchmarks/real_envs.py --task lbf --seeds 3 --total-timesteps 30000
    python benchmarks/real_envs.py --task rware --seeds 3 --total-timesteps 1000000   # the target
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from sb3_qmix.experiments.runner import RESULT_FILE, run_dir_of, run_suite  # noqa: E402
from sb3_qmix.experiments.suite import load_suite  # noqa: E402

SUITE = ROOT / "examples" / "configs" / "real_envs_suite.yaml"
ARMS = ("qmix", "qmix_expert", "control_random")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--task", choices=["lbf", "rware"], default="lbf")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--total-timesteps", type=int, default=30_000)
    parser.add_argument("--runs-dir", default=None, help="default: runs/real_envs_<task>_<steps>")
    args = parser.parse_args()

    suite = load_suite(SUITE, seeds=args.seeds)
    names = [f"{args.task}_{arm}" for arm in ARMS]
    runs_dir = Path(args.runs_dir or ROOT / "runs" / f"real_envs_{args.task}_{args.total_timesteps}")
    outcome = run_suite(suite, runs_dir, workers=1, experiments=names, total_timesteps=args.total_timesteps, threads=1)
    if outcome.failed:
        for run in outcome.failed:
            print(f"FAILED {run.experiment} seed {run.seed}: {run.error}", file=sys.stderr)

    print(f"\n{suite.experiments[names[0]].env}, {args.total_timesteps} env steps, seeds 0..{args.seeds - 1}\n")
    print("| experiment | seed | final return (mean ± std) | last curve point | expert steps | env steps/s |")
    print("|---|---|---|---|---|---|")
    summary: dict[str, list[float]] = {}
    for name in names:
        for seed in suite.seeds:
            path = run_dir_of(runs_dir, name, seed) / RESULT_FILE
            if not path.is_file():
                continue
            r = json.loads(path.read_text())
            share = r.get("n_expert_steps", 0) / max(r.get("n_steps", 0) or args.total_timesteps, 1)
            speed = args.total_timesteps / max(r["train_time"], 1e-9)
            last = r.get("last_eval_return")
            print(
                f"| {name} | {seed} | {r['final_return']:.3f} ± {r['final_std']:.3f} | "
                f"{'-' if last is None else f'{last:.3f}'} | {100 * share:.1f}% | {speed:.0f} |"
            )
            summary.setdefault(name, []).append(r["final_return"])
    print("\n| experiment | mean final return over seeds (± std) |\n|---|---|")
    for name, values in summary.items():
        print(f"| {name} | {np.mean(values):.3f} ± {np.std(values):.3f} (n={len(values)}) |")


if __name__ == "__main__":
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    main()
