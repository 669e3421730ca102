"""``sb3-qmix plot``: learning curves (IQM, 95% bootstrap CIs) and a markdown results table of a runs folder."""

from __future__ import annotations

import argparse
import sys


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``plot``.

    :param subparsers: the CLI's subparsers.
    :return: the parser.
    """
    parser = subparsers.add_parser(
        "plot",
        help="learning-curve PNGs and a markdown results table from `sb3-qmix benchmark` runs",
        description="Read RUNS_DIR/<experiment>/seed_<n>/{eval.csv,result.json}; write learning_curves*.png "
        "(IQM over seeds with 95%% stratified-bootstrap CIs, as rliable computes them; one figure per env config) "
        "and results.md (final return, AUC, steps to 90% of the random-to-scripted gap, expert query rate, wall "
        "time). Needs the experiments extra: pip install 'sb3_qmix[experiments]'.",
    )
    parser.add_argument("runs_dir", metavar="RUNS_DIR", help="the runs folder of `sb3-qmix benchmark`")
    parser.add_argument("--out", default=None, help="where the PNGs and results.md go (default: RUNS_DIR)")
    parser.add_argument("--random", type=float, default=None, help="random-policy return (default: references.json)")
    parser.add_argument("--scripted", type=float, default=None, help="scripted-policy return (default: references.json)")
    parser.add_argument("--gap", type=float, default=0.9, help="fraction of the random-to-scripted gap (default 0.9)")
    parser.add_argument("--reps", type=int, default=2000, help="bootstrap resamples (default 2000)")
    parser.add_argument("--include-unfinished", action="store_true", help="also use runs without result.json")
    parser.set_defaults(func=run)
    return parser


def run(args: argparse.Namespace) -> int:
    """Make the report.

    :param args: parsed arguments.
    :return: exit code: 0 written, 1 a package is missing, 2 bad input.
    """
    if not 0.0 < args.gap <= 1.0 or args.reps < 1:
        print("sb3-qmix plot: error: --gap must be in (0, 1] and --reps >= 1", file=sys.stderr)
        return 2
    from sb3_qmix.experiments.plotting import make_report

    try:
        report = make_report(
            args.runs_dir, args.out, random=args.random, scripted=args.scripted, gap=args.gap, reps=args.reps,
            include_unfinished=args.include_unfinished,
        )  # fmt: skip
    except FileNotFoundError as exc:
        print(f"sb3-qmix plot: error: {exc}", file=sys.stderr)
        return 2
    except ImportError as exc:
        print(f"sb3-qmix plot: error: {exc}", file=sys.stderr)
        return 1
    print(report.table)
    print(f"\nwrote {report.table_path} and {', '.join(str(p) for p in report.figures)}")
    return 0
