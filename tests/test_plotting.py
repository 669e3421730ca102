"""``sb3-qmix plot`` on small synthetic runs folders: IQM and bootstrap CIs, the results table, the PNGs."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from sb3_qmix.cli import main
from sb3_qmix.experiments.evaluation import CSV_COLUMNS
from sb3_qmix.experiments.plotting import iqm_with_ci, make_report, normalized_auc, steps_to_reach

pytest.importorskip("rliable", reason="plotting needs the experiments extra (pip install -e .[experiments])")

STEPS = [0, 1000, 2000, 3000]


def write_run(runs: Path, experiment: str, seed: int, returns: list[float], final: float | None, n_agents: int = 3,
              query_rate: float | None = None, wall: float = 60.0) -> None:  # fmt: skip
    run_dir = runs / experiment / f"seed_{seed}"
    run_dir.mkdir(parents=True)
    lines = [",".join(CSV_COLUMNS)]
    lines += [f"{s},{r},1.0,{query_rate or 0},0,{i * 10},{i * 9}" for i, (s, r) in enumerate(zip(STEPS, returns, strict=True))]
    (run_dir / "eval.csv").write_text("\n".join(lines) + "\n")
    env = {"env": "simple_spread_v3", "env_kwargs": {"N": n_agents}, "eval_seed": 10000, "eval_episodes": 20}
    if final is not None:
        result = {"final_return": final, "wall_time": wall, "query_rate": query_rate, "env": env, "seed": seed}
        (run_dir / "result.json").write_text(json.dumps(result))
    (runs / experiment / "references.json").write_text(json.dumps({"env": env, "random": -80.0, "scripted": -30.0}))


@pytest.fixture
def runs(tmp_path: Path) -> Path:
    runs = tmp_path / "runs"
    # "expert": 3 seeds reach -34 (90% of the gap from -80 to -30 is -35) at 2000 steps; seed 3 is an outlier.
    for seed, final in enumerate([-30.0, -31.0, -32.0, -300.0]):
        curve = [-80.0, -50.0, -34.0, -31.0] if seed < 3 else [-80.0, -200.0, -250.0, -300.0]
        write_run(runs, "expert", seed, curve, final, query_rate=0.1 * (seed + 1), wall=100.0)
    write_run(runs, "expert", 4, [-80.0, -79.0, -78.0, -77.0], final=None)  # unfinished: left out by default
    for seed in range(4):
        write_run(runs, "plain", seed, [-80.0, -70.0, -60.0, -50.0 - seed], final=-50.0 - seed)
    for seed in range(2):
        write_run(runs, "plain_n5", seed, [-200.0, -180.0, -170.0, -160.0], final=-160.0, n_agents=5)
    return runs


@pytest.mark.filterwarnings("ignore::FutureWarning")  # arch deprecates the random_state rliable passes
def test_statistics():
    scores = np.array([-30.0, -31.0, -32.0, -300.0])
    point, low, high = iqm_with_ci(scores, reps=500)
    assert point[0] == pytest.approx(-31.5)  # the interquartile mean ignores the outlier (the mean is -98.25)
    assert low[0] <= point[0] <= high[0]
    # The CI is rliable's own: the same stratified bootstrap and seed give the same interval.
    from rliable import library, metrics

    _, intervals = library.get_interval_estimates(
        {"x": scores[:, None]}, lambda x: np.array([metrics.aggregate_iqm(x)]), reps=500, random_state=np.random.RandomState(0)
    )
    assert np.allclose([low[0], high[0]], intervals["x"][:, 0])
    assert normalized_auc(np.array([0, 10, 20]), np.array([-10.0, -10.0, -10.0])) == pytest.approx(-10.0)
    assert normalized_auc(np.array([0, 10]), np.array([0.0, -20.0])) == pytest.approx(-10.0)
    assert steps_to_reach(np.array([0, 5, 10]), np.array([-9.0, -4.0, -1.0]), -5.0) == 5
    assert steps_to_reach(np.array([0, 5]), np.array([-9.0, -8.0]), -5.0) is None


def test_report_table_and_figures(runs, tmp_path):
    report = make_report(runs, tmp_path / "out", reps=500)
    cells = [[c.strip() for c in line.strip("|").split("|")] for line in report.table.splitlines()[2:]]
    rows = {row[0]: row for row in cells}
    assert list(rows) == ["expert", "plain", "plain_n5"]
    expert = rows["expert"]
    assert expert[1] == "simple_spread_v3 N=3" and expert[2] == "4 of 5"  # the unfinished run is left out
    assert expert[3].startswith("-31.5 [")  # final return IQM
    assert expert[5] == "2.0k (3/4 runs)"  # steps to 90% of the gap: median over seeds, the outlier never
    assert expert[6] == "0.250" and expert[7] == "100 s"  # mean query rate and wall time
    plain = rows["plain"]
    assert plain[5] == "not reached (0/4 runs)" and plain[6] == "-"
    assert plain[4].startswith(f"{normalized_auc(np.array(STEPS), np.array([-80.0, -70.0, -60.0, -51.5])):.1f} [")
    # One figure per env config (N=3 and N=5), both real PNGs, linked from results.md.
    assert sorted(p.name for p in report.figures) == [
        "learning_curves_simple_spread_v3_N_3.png", "learning_curves_simple_spread_v3_N_5.png"
    ]  # fmt: skip
    for path in report.figures:
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 10_000
    text = report.table_path.read_text()
    assert (
        report.table in text
        and "random -80.00, scripted -30.00" in text
        and "](learning_curves_simple_spread_v3_N_3.png)" in text
    )
    # The IQM curve of "expert" at each step is the IQM over its 4 finished seeds.
    summary = next(s for s in report.summaries if s.name == "expert")
    assert summary.curve is not None and list(summary.curve[0]) == STEPS
    assert summary.curve[1][1] == pytest.approx(-50.0)  # middle two of (-50, -50, -50, -200)


def test_plot_command(runs, tmp_path, capsys):
    out = tmp_path / "plots"
    assert main(["plot", str(runs), "--out", str(out), "--reps", "200", "--random", "-100", "--scripted", "-50"]) == 0
    printed = capsys.readouterr().out
    assert "| plain | simple_spread_v3 N=3 | 4 |" in printed and (out / "results.md").is_file()
    # with these references the target is -55: "plain" reaches it at 3000 steps on every seed
    assert "3.0k (4/4 runs)" in printed
    assert main(["plot", str(runs), "--out", str(out), "--include-unfinished", "--reps", "200"]) == 0
    assert "| expert | simple_spread_v3 N=3 | 5 |" in capsys.readouterr().out


def test_plot_bad_input_and_missing_package(runs, tmp_path, capsys, monkeypatch):
    assert main(["plot", str(tmp_path / "nowhere")]) == 2
    assert "no such folder" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert main(["plot", str(tmp_path / "empty")]) == 2
    assert "no <experiment>/seed_<n>/eval.csv" in capsys.readouterr().err
    assert main(["plot", str(runs), "--gap", "0"]) == 2
    monkeypatch.setitem(sys.modules, "rliable", None)  # as if not installed
    assert main(["plot", str(runs), "--out", str(tmp_path / "o")]) == 1
    assert "pip install 'sb3_qmix[experiments]'" in capsys.readouterr().err


def test_interval_cells_keep_the_digits_small_returns_need():
    """LBF / RWARE returns lie in [0, 1]: one decimal would print 0.2 [0.1, 0.3] for 0.215 [0.05, 0.275]."""
    from sb3_qmix.experiments.plotting import _ci

    assert _ci((0.215, 0.05, 0.275)) == "0.215 [0.050, 0.275]"
    assert _ci((-42.84, -45.1, -40.0)) == "-42.8 [-45.1, -40.0]"
    assert _ci(None) == "-"
