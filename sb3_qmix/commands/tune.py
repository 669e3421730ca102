"""``sb3-qmix tune``: an Optuna study over the search space of a config's ``tune`` block, resumable."""

from __future__ import annotations

import argparse
from pathlib import Path

#: what Ctrl-C prints after "sb3-qmix tune: interrupted."
INTERRUPTED = "Run the same command again to resume the study: the trial that was running is queued again."


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``tune``.

    :param subparsers: the CLI's subparsers.
    :return: the parser.
    """
    parser = subparsers.add_parser(
        "tune",
        help="search hyper-parameters with Optuna over a config's 'tune' block (pruned, resumable)",
        description="Sample the search space of CONFIG.yaml's 'tune' block with Optuna (TPE), train each trial for "
        "the config's total_timesteps, prune trials whose evaluation curve falls below the median, and write the "
        "best trial's config to OUT_DIR/best.yaml (sb3-qmix train takes it). The study lives in --storage: run the "
        "same command again to resume it; --trials counts the study's finished trials. Each trial must train long "
        "enough to learn (past learning_starts, tens of thousands of steps on simple_spread): a shorter budget ranks "
        "policies that all score like random play. Needs the optuna extra: "
        "pip install 'sb3_qmix[optuna]'.",
    )
    parser.add_argument("config", metavar="CONFIG.yaml", help="experiment config with a 'tune' block")
    parser.add_argument("--trials", type=int, required=True, help="finished trials (complete or pruned) the study should have")
    parser.add_argument(
        "--storage", default=None,
        help="Optuna storage: a URL (sqlite:///study.db, postgresql://...) or a journal file ending in .log, which "
        "trials on several machines can share over NFS (sqlite cannot) (default: OUT_DIR/study.db, or "
        "OUT_DIR/study.log with --launcher ray)",
    )  # fmt: skip
    parser.add_argument("--study-name", default=None, help="the study in the storage (default: the config's name)")
    parser.add_argument("--out-dir", default=None, help="trial folders and best.yaml (default: runs/tune/<config name>)")
    parser.add_argument(
        "--launcher", choices=("local", "ray"), default="local",
        help="local: one trial after another in this process; ray: trials as Ray tasks (needs the ray extra)",
    )  # fmt: skip
    parser.add_argument("--address", default=None, help="the Ray cluster (default: RAY_ADDRESS, else a new local one)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads per trial")
    parser.add_argument("-v", "--verbose", action="store_true", help="print each trial's evaluations")
    parser.set_defaults(func=run, on_interrupt=INTERRUPTED)
    return parser


def run(args: argparse.Namespace) -> int:
    """Run the study.

    :param args: parsed arguments.
    :return: exit code: 0 done, 1 no trial completed or a missing package, 2 bad input.
    """
    from sb3_qmix.commands.errors import run_reporting_errors

    return run_reporting_errors("tune", lambda: _run(args))


def _run(args: argparse.Namespace) -> int:
    from sb3_qmix.experiments.config import load_config
    from sb3_qmix.experiments.tuning import tune

    config = load_config(args.config)
    out_dir = Path(args.out_dir) if args.out_dir else Path("runs") / "tune" / config.name
    outcome = tune(
        config, args.trials, out_dir, storage=args.storage, study_name=args.study_name, launcher=args.launcher,
        address=args.address, threads=args.threads, verbose=int(args.verbose),
    )  # fmt: skip
    counts = {s: sum(t.state == s for t in outcome.trials) for s in ("complete", "pruned", "failed")}
    print(
        f"\n{len(outcome.trials)} trials run now ({counts['complete']} complete, {counts['pruned']} pruned, "
        f"{counts['failed']} failed); the study has {outcome.n_finished} finished of {args.trials}"
    )
    stopped = outcome.n_finished < args.trials  # trials kept failing
    if stopped:
        print("Stopped: trials failed several times in a row (see their error.txt); fix the cause and run again.")
    if outcome.best_config is None:
        print("No trial completed: no best config. Run the same command again to go on.")
        return 1
    params = ", ".join(f"{k}={v}" for k, v in outcome.best_params.items())
    print(f"Best return {outcome.best_value:.2f} with {params}")
    print(f"Best config: {outcome.best_config}  (train it: sb3-qmix train {outcome.best_config})")
    return 1 if stopped else 0
