"""``sb3-qmix benchmark``: run a suite of experiments over seeds, in parallel, resumably."""

from __future__ import annotations

import argparse
from pathlib import Path

#: what Ctrl-C prints after "sb3-qmix benchmark: interrupted."
INTERRUPTED = (
    "Run the same command again to resume: finished runs are kept, unfinished ones restart from their last checkpoint."
)


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``benchmark``.

    :param subparsers: the CLI's subparsers.
    :return: the parser.
    """
    parser = subparsers.add_parser(
        "benchmark",
        help="run every experiment of a suite YAML over seeds (parallel workers, resumable)",
        description="Run each (experiment, seed) of SUITE.yaml into RUNS_DIR/<experiment>/seed_<n>/ (config.yaml, "
        "eval.csv, TensorBoard events, checkpoints, model.zip, result.json). Run it again to resume: runs with "
        "result.json are skipped, unfinished ones restart from their last checkpoint. Then: sb3-qmix plot RUNS_DIR.",
    )
    parser.add_argument("suite", metavar="SUITE.yaml", help="suite file (see examples/configs/paper_suite.yaml)")
    parser.add_argument(
        "--seeds", type=_seed_count_or_list, default=None,
        help="N: run seeds 0..N-1; or a comma list such as 1,2 (one seed: 2,) (default: the suite's 'seeds')",
    )  # fmt: skip
    parser.add_argument(
        "--workers", type=int, default=None,
        help="runs at once: local processes (default 1: in this process), or with --launcher ray the most Ray "
        "tasks in flight (default: the cluster's CPUs)",
    )  # fmt: skip
    parser.add_argument("--runs-dir", default=None, help="where runs go (default: runs/<suite name>)")
    parser.add_argument("--experiments", nargs="+", default=None, metavar="NAME", help="only these experiments")
    parser.add_argument("--total-timesteps", type=int, default=None, help="replace every config's budget")
    parser.add_argument("--threads", type=int, default=1, help="torch threads per worker")
    parser.add_argument(
        "--launcher", choices=("local", "ray"), default="local",
        help="local: --workers processes on this machine; ray: each run a Ray task (one CPU, or a GPU for "
        "algorithm.device: cuda), RUNS_DIR on storage every node sees (needs pip install 'sb3_qmix[ray]')",
    )  # fmt: skip
    parser.add_argument(
        "--address", default=None,
        help="the Ray cluster (e.g. auto, or ray://HOST:10001; default: RAY_ADDRESS, else a new local cluster)",
    )  # fmt: skip
    parser.add_argument("--dry-run", action="store_true", help="list the runs and their status, train nothing")
    parser.add_argument("-v", "--verbose", action="store_true", help="print each evaluation and checkpoint")
    parser.set_defaults(func=run, on_interrupt=INTERRUPTED)
    return parser


def _seed_count_or_list(text: str) -> int | list[int]:
    """``--seeds``: a count (``3``: seeds 0..2) or a comma list (``1,2``, or ``2,`` for seed 2 alone); the suite's
    rules check the values."""
    try:
        return [int(part) for part in text.split(",") if part.strip()] if "," in text else int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a count such as 3 or a list such as 1,2, got {text!r}") from None


def run(args: argparse.Namespace) -> int:
    """Run the suite.

    :param args: parsed arguments.
    :return: exit code: 0 all runs finished, 1 some failed or a missing package, 2 bad input.
    """
    from sb3_qmix.commands.errors import run_reporting_errors

    return run_reporting_errors("benchmark", lambda: _run(args))


def _run(args: argparse.Namespace) -> int:
    from sb3_qmix.experiments.runner import plan_jobs, run_status, run_suite
    from sb3_qmix.experiments.suite import load_suite

    if args.workers is not None and args.workers < 1:
        raise ValueError("--workers must be >= 1")
    suite = load_suite(args.suite, seeds=args.seeds)
    runs_dir = Path(args.runs_dir) if args.runs_dir else Path("runs") / Path(args.suite).stem
    if args.dry_run:
        for job in plan_jobs(suite, runs_dir, args.experiments, args.total_timesteps):
            print(f"{job.experiment} seed {job.seed}: {run_status(job.run_dir)} ({job.run_dir})")
        return 0
    outcome = run_suite(
        suite, runs_dir, workers=args.workers, experiments=args.experiments, total_timesteps=args.total_timesteps,
        threads=args.threads, verbose=int(args.verbose), launcher=args.launcher, address=args.address,
    )  # fmt: skip
    counts = {status: sum(r.status == status for r in outcome.runs) for status in ("done", "skipped", "failed", "busy")}
    busy = f", {counts['busy']} left to the other process training them" if counts["busy"] else ""
    print(
        f"\n{len(outcome.runs)} runs in {outcome.wall_time:.0f} s: {counts['done']} trained, "
        f"{counts['skipped']} already finished, {counts['failed']} failed{busy}"
    )
    for failed in outcome.failed:
        print(f"  FAILED {failed.experiment} seed {failed.seed}: {failed.error} (see its error.txt)")
    if outcome.failed:
        print("Run the same command again to resume the unfinished runs.")
        return 1
    print(f"Results: sb3-qmix plot {runs_dir}")
    return 0
