"""Aggregate a runs folder into learning-curve PNGs and a markdown results table.

Across the seeds of an experiment, curves and final returns are summarised by the interquartile
mean (IQM) with 95% stratified-bootstrap confidence intervals, as the ``rliable`` package computes
them (Agarwal et al., 2021, *Deep RL at the Edge of the Statistical Precipice*). With one task per
experiment the stratified bootstrap resamples the runs.

Table columns: final return (``result.json``: ``final_episodes`` greedy episodes at the end), the
area under the evaluation curve divided by its length in steps (the mean return over training),
the env steps at which a run's curve first reaches ``random + 0.9 * (scripted - random)``
(median over seeds; runs that never reach it count as infinitely late), the fraction of env
steps handed to the expert, and the wall time of a run (training and evaluation, summed over
restarts).
"""

from __future__ import annotations

import json
import math
import os
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sb3_qmix.experiments.evaluation import read_curve

EXTRA_HINT = "pip install 'sb3_qmix[experiments]'"


def _require(module: str) -> Any:
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise ImportError(f"`sb3-qmix plot` needs {module.split('.')[0]} ({exc}). Fix: {EXTRA_HINT}.") from exc


@dataclass
class RunData:
    """One run's files.

    :param experiment: experiment name.
    :param seed: seed.
    :param steps: evaluation steps, shape (T,).
    :param returns: mean team return at each, shape (T,).
    :param result: ``result.json`` (``None`` for an unfinished run).
    """

    experiment: str
    seed: int
    steps: np.ndarray
    returns: np.ndarray
    result: dict[str, Any] | None = None


@dataclass
class ExperimentSummary:
    """One row of the results table, with what its curve needs.

    :param name: experiment name.
    :param env_label: the env and its kwargs, e.g. ``simple_spread_v3 N=5``.
    :param runs: the runs summarised.
    :param n_found: runs found in the folder (finished or not).
    :param references: ``random`` and ``scripted`` returns (either may be ``None``).
    """

    name: str
    env_label: str
    runs: list[RunData]
    n_found: int
    references: dict[str, float | None] = field(default_factory=dict)
    final: tuple[float, float, float] | None = None  # IQM, CI low, CI high
    auc: tuple[float, float, float] | None = None
    steps_to_target: list[int | None] = field(default_factory=list)
    target: float | None = None
    query_rate: float | None = None
    wall_time: float | None = None
    curve: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None  # steps, IQM, low, high


# ---------------------------------------------------------------------------------------------
# reading
# ---------------------------------------------------------------------------------------------


def load_runs(runs_dir: str | os.PathLike[str], include_unfinished: bool = False) -> dict[str, list[RunData]]:
    """Read every ``<experiment>/seed_<n>/eval.csv`` (and ``result.json``) under ``runs_dir``.

    :param runs_dir: the runs folder of ``sb3-qmix benchmark``.
    :param include_unfinished: also take runs without ``result.json``.
    :return: runs by experiment (experiments sorted by name, runs by seed).
    :raises FileNotFoundError: if the folder does not exist or holds no run.
    """
    runs_dir = Path(runs_dir)
    if not runs_dir.is_dir():
        raise FileNotFoundError(f"{runs_dir}: no such folder. Fix: give the RUNS_DIR of `sb3-qmix benchmark`.")
    out: dict[str, list[RunData]] = {}
    for csv_path in sorted(runs_dir.glob("*/seed_*/eval.csv")):
        run_dir = csv_path.parent
        match = re.fullmatch(r"seed_(\d+)", run_dir.name)
        if match is None:
            continue
        result_path = run_dir / "result.json"
        result = json.loads(result_path.read_text()) if result_path.is_file() else None
        if result is None and not include_unfinished:
            continue
        rows = read_curve(csv_path)
        if not rows:
            continue
        steps = np.array([r["timesteps"] for r in rows], dtype=np.int64)
        returns = np.array([r["mean_return"] for r in rows], dtype=np.float64)
        out.setdefault(run_dir.parent.name, []).append(
            RunData(run_dir.parent.name, int(match.group(1)), steps, returns, result)
        )
    if not out and not any(runs_dir.glob("*/seed_*/eval.csv")):
        raise FileNotFoundError(
            f"{runs_dir}: no <experiment>/seed_<n>/eval.csv found. Fix: give the RUNS_DIR of `sb3-qmix benchmark`."
        )
    for runs in out.values():
        runs.sort(key=lambda r: r.seed)
    return dict(sorted(out.items()))


def _env_label(experiment_dir: Path, runs: list[RunData]) -> str:
    env: dict[str, Any] | None = None
    for run in runs:
        if run.result is not None and "env" in run.result:
            env = run.result["env"]
            break
    if env is None and (experiment_dir / "references.json").is_file():
        env = json.loads((experiment_dir / "references.json").read_text()).get("env")
    if env is None:
        return "?"
    kwargs = " ".join(f"{k}={v}" for k, v in sorted((env.get("env_kwargs") or {}).items()))
    return f"{env['env']} {kwargs}".strip()


# ---------------------------------------------------------------------------------------------
# statistics
# ---------------------------------------------------------------------------------------------


def iqm(values: np.ndarray, axis: int = 0) -> np.ndarray:
    """Interquartile mean (rliable's ``aggregate_iqm``: scipy's 25% trimmed mean).

    :param values: scores.
    :param axis: the axis of the runs.
    :return: the IQM along ``axis``.
    """
    from scipy import stats

    return stats.trim_mean(np.asarray(values, dtype=np.float64), proportiontocut=0.25, axis=axis)


def iqm_with_ci(scores: np.ndarray, reps: int = 2_000, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """IQM over runs with a 95% stratified-bootstrap CI (``rliable.library.get_interval_estimates``).

    :param scores: ``(n_runs,)`` or ``(n_runs, T)`` (T points of a curve, each summarised on its own).
    :param reps: bootstrap resamples.
    :param seed: the bootstrap's random seed.
    :return: IQM, CI low, CI high, each ``(T,)`` (``(1,)`` for 1-D scores).
    """
    scores = np.asarray(scores, dtype=np.float64)
    if scores.ndim == 1:
        scores = scores[:, None]
    n_runs, length = scores.shape
    point = iqm(scores, axis=0)
    if n_runs < 2:  # nothing to resample
        return point, point.copy(), point.copy()
    library = _require("rliable.library")

    def aggregate(x: np.ndarray) -> np.ndarray:  # x: (n_runs, n_tasks=1, T) -> (T,)
        return iqm(x.reshape(-1, x.shape[-1]), axis=0)

    with warnings.catch_warnings():  # arch (under rliable) deprecates the random_state rliable passes
        warnings.simplefilter("ignore", FutureWarning)
        _, intervals = library.get_interval_estimates(
            {"x": scores[:, None, :]}, aggregate, reps=reps, random_state=np.random.RandomState(seed)
        )
    low, high = intervals["x"]
    return point, np.asarray(low).reshape(length), np.asarray(high).reshape(length)


def normalized_auc(steps: np.ndarray, returns: np.ndarray) -> float:
    """Area under a curve divided by its length in steps: the mean return over training.

    :param steps: evaluation steps, increasing.
    :param returns: returns at those steps.
    :return: the normalised area (the single value for a one-point curve).
    """
    steps, returns = np.asarray(steps, dtype=np.float64), np.asarray(returns, dtype=np.float64)
    if len(steps) < 2 or steps[-1] == steps[0]:
        return float(returns[-1])
    area = float(np.sum(np.diff(steps) * (returns[1:] + returns[:-1]) / 2))
    return area / float(steps[-1] - steps[0])


def steps_to_reach(steps: np.ndarray, returns: np.ndarray, target: float) -> int | None:
    """:return: the first evaluation step whose return is at least ``target`` (``None``: never)."""
    hits = np.flatnonzero(np.asarray(returns) >= target)
    return int(np.asarray(steps)[hits[0]]) if hits.size else None


def common_grid(runs: list[RunData]) -> tuple[np.ndarray, np.ndarray]:
    """Put the runs' curves on one grid: the steps of the first run up to the shortest run's end.

    :param runs: the runs (at least one).
    :return: steps ``(T,)`` and returns ``(n_runs, T)`` (linearly interpolated where steps differ).
    """
    end = min(int(run.steps[-1]) for run in runs)
    grid = runs[0].steps[runs[0].steps <= end]
    values = np.stack([np.interp(grid, run.steps, run.returns) for run in runs])
    return grid, values


def summarize(
    runs_dir: str | os.PathLike[str],
    random: float | None = None,
    scripted: float | None = None,
    gap: float = 0.9,
    reps: int = 2_000,
    include_unfinished: bool = False,
    seed: int = 0,
) -> list[ExperimentSummary]:
    """Summarise every experiment of a runs folder.

    :param runs_dir: the runs folder.
    :param random: random-policy return for the gap (default: each experiment's ``references.json``).
    :param scripted: scripted-policy return for the gap (same default).
    :param gap: fraction of the random-to-scripted gap for the "steps to" column.
    :param reps: bootstrap resamples.
    :param include_unfinished: also take runs without ``result.json`` (their final returns are the
        curve's last point, and the curve is cut to the shortest run).
    :param seed: the bootstrap's random seed.
    :return: one summary per experiment.
    """
    runs_dir = Path(runs_dir)
    by_experiment = load_runs(runs_dir, include_unfinished)
    summaries = []
    for name, runs in by_experiment.items():
        experiment_dir = runs_dir / name
        refs: dict[str, float | None] = {"random": None, "scripted": None}
        if (experiment_dir / "references.json").is_file():
            stored = json.loads((experiment_dir / "references.json").read_text())
            refs.update({k: stored.get(k) for k in ("random", "scripted")})
        if random is not None:
            refs["random"] = random
        if scripted is not None:
            refs["scripted"] = scripted
        n_found = len(list(experiment_dir.glob("seed_*/eval.csv")))
        summary = ExperimentSummary(name, _env_label(experiment_dir, runs), runs, n_found, refs)
        finals = np.array([run.result["final_return"] if run.result else run.returns[-1] for run in runs])
        aucs = np.array([normalized_auc(run.steps, run.returns) for run in runs])
        grid, values = common_grid(runs)
        # One bootstrap for all columns (final, AUC, each curve point): each column's CI is its own percentile interval.
        point, low, high = iqm_with_ci(np.column_stack([finals, aucs, values]), reps, seed)
        summary.final = (float(point[0]), float(low[0]), float(high[0]))
        summary.auc = (float(point[1]), float(low[1]), float(high[1]))
        summary.curve = (grid, point[2:], low[2:], high[2:])
        if refs["random"] is not None and refs["scripted"] is not None:
            summary.target = float(refs["random"] + gap * (refs["scripted"] - refs["random"]))
            summary.steps_to_target = [steps_to_reach(run.steps, run.returns, summary.target) for run in runs]
        rates = [float(run.result["query_rate"]) for run in runs if run.result and run.result.get("query_rate") is not None]
        summary.query_rate = float(np.mean(rates)) if rates else None
        walls = [run.result["wall_time"] for run in runs if run.result and run.result.get("wall_time") is not None]
        summary.wall_time = float(np.mean(walls)) if walls else None
        summaries.append(summary)
    return summaries


# ---------------------------------------------------------------------------------------------
# table and plots
# ---------------------------------------------------------------------------------------------


def _steps(value: float) -> str:
    if value >= 1e6:
        return f"{value / 1e6:.2f}M"
    if value >= 1e3:
        return f"{value / 1e3:.1f}k"
    return f"{value:.0f}"


def _ci(values: tuple[float, float, float] | None) -> str:
    if values is None:
        return "-"
    point, low, high = values
    # one decimal for returns like simple_spread's (tens), three for returns within [-1, 1] (LBF, RWARE)
    digits = 1 if max(abs(point), abs(low), abs(high)) >= 1 else 3
    return f"{point:.{digits}f} [{low:.{digits}f}, {high:.{digits}f}]"


def _median_steps(summary: ExperimentSummary) -> str:
    if summary.target is None:
        return "- (no scripted reference)"
    reached = [s for s in summary.steps_to_target if s is not None]
    n = len(summary.steps_to_target)
    values = np.array([s if s is not None else math.inf for s in summary.steps_to_target], dtype=np.float64)
    median = float(np.median(values))
    text = _steps(median) if math.isfinite(median) else "not reached"
    return f"{text} ({len(reached)}/{n} runs)"


def _wall(seconds: float | None) -> str:
    if seconds is None:
        return "-"
    return f"{seconds / 60:.1f} min" if seconds >= 120 else f"{seconds:.0f} s"


def results_table(summaries: list[ExperimentSummary], gap: float = 0.9) -> str:
    """The markdown results table.

    :param summaries: from :func:`summarize`.
    :param gap: the gap fraction used (for the header).
    :return: the table.
    """
    header = (
        f"| experiment | env | runs | final return, IQM [95% CI] | AUC (mean return over training), IQM [95% CI] "
        f"| steps to {gap:.0%} of random-to-scripted gap (median) | expert query rate | wall time (mean) |"
    )
    lines = [header, "|---|---|---|---|---|---|---|---|"]
    for s in summaries:
        rate = f"{s.query_rate:.3f}" if s.query_rate is not None else "-"
        runs = f"{len(s.runs)}" + (f" of {s.n_found}" if s.n_found != len(s.runs) else "")
        cells = [s.name, s.env_label, runs, _ci(s.final), _ci(s.auc), _median_steps(s), rate, _wall(s.wall_time)]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot_curves(summaries: list[ExperimentSummary], path: str | os.PathLike[str], title: str = "", gap: float = 0.9) -> None:
    """Plot the experiments' IQM curves with their 95% CIs (and the reference returns) into a PNG.

    :param summaries: experiments of one env config (their references are drawn from the first).
    :param path: the PNG file.
    :param title: the plot's title.
    :param gap: the gap fraction of the target line.
    """
    matplotlib = _require("matplotlib")
    matplotlib.use("Agg")
    plt = _require("matplotlib.pyplot")

    fig, ax = plt.subplots(figsize=(7.5, 4.5))
    for s in summaries:
        assert s.curve is not None
        steps, point, low, high = s.curve
        (line,) = ax.plot(steps, point, label=f"{s.name} ({len(s.runs)} runs)")
        ax.fill_between(steps, low, high, alpha=0.2, color=line.get_color())
    refs = summaries[0].references
    if refs.get("scripted") is not None:
        ax.axhline(refs["scripted"], color="k", ls="--", lw=1, label=f"scripted ({refs['scripted']:.1f})")
    if refs.get("random") is not None:
        ax.axhline(refs["random"], color="gray", ls=":", lw=1, label=f"random ({refs['random']:.1f})")
    if summaries[0].target is not None:
        ax.axhline(summaries[0].target, color="g", ls="-.", lw=0.8, label=f"{gap:.0%} of the gap")
    ax.set_xlabel("env steps")
    ax.set_ylabel("team return (greedy evaluation)")
    ax.set_title(title or "IQM and 95% stratified-bootstrap CI over runs")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


@dataclass
class Report:
    """What :func:`make_report` wrote.

    :param table: the markdown table.
    :param table_path: the markdown file.
    :param figures: the PNG files, one per env config.
    :param summaries: the experiment summaries.
    """

    table: str
    table_path: Path
    figures: list[Path]
    summaries: list[ExperimentSummary]


def _slug(text: str) -> str:
    return re.sub(r"[^\w.\-]+", "_", text).strip("_") or "env"


def make_report(
    runs_dir: str | os.PathLike[str],
    out_dir: str | os.PathLike[str] | None = None,
    random: float | None = None,
    scripted: float | None = None,
    gap: float = 0.9,
    reps: int = 2_000,
    include_unfinished: bool = False,
) -> Report:
    """Write learning-curve PNGs (one per env config) and ``results.md`` for a runs folder.

    :param runs_dir: the runs folder of ``sb3-qmix benchmark``.
    :param out_dir: where the files go (default: ``runs_dir``).
    :param random: random-policy return (default: from ``references.json``).
    :param scripted: scripted-policy return (default: from ``references.json``).
    :param gap: fraction of the random-to-scripted gap for the "steps to" column.
    :param reps: bootstrap resamples.
    :param include_unfinished: also take runs without ``result.json``.
    :return: the report.
    """
    _require("rliable")
    _require("matplotlib")
    summaries = summarize(runs_dir, random, scripted, gap, reps, include_unfinished)
    if not summaries:
        raise FileNotFoundError(f"{runs_dir}: no finished run (result.json) yet. Fix: pass --include-unfinished.")
    out = Path(out_dir) if out_dir is not None else Path(runs_dir)
    out.mkdir(parents=True, exist_ok=True)
    groups: dict[str, list[ExperimentSummary]] = {}
    for s in summaries:
        groups.setdefault(s.env_label, []).append(s)
    figures = []
    for label, members in groups.items():
        path = out / ("learning_curves.png" if len(groups) == 1 else f"learning_curves_{_slug(label)}.png")
        plot_curves(members, path, title=f"{label}: IQM and 95% stratified-bootstrap CI over runs", gap=gap)
        figures.append(path)
    table = results_table(summaries, gap)
    refs_lines = []
    for label, members in groups.items():
        refs = members[0].references
        parts = [f"{k} {v:.2f}" for k, v in refs.items() if v is not None]
        refs_lines.append(f"- {label}: {', '.join(parts) or 'no reference returns'}")
    images = "\n".join(f"![{p.stem}]({p.name})" for p in figures)
    text = (
        f"# Results: {Path(runs_dir).name}\n\n{table}\n\n"
        f"IQM: interquartile mean over runs; CI: 95% stratified bootstrap (rliable, {reps} resamples). "
        "Reference returns (random policy, scripted Hungarian policy):\n\n" + "\n".join(refs_lines) + f"\n\n{images}\n"
    )
    table_path = out / "results.md"
    table_path.write_text(text, encoding="utf-8")
    return Report(table, table_path, figures, summaries)
