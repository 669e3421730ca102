"""benchmarks/paired.py: the paired differences and the gain share the query-efficiency study reports."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from benchmark_scripts import load_benchmark


def paired_module():
    return load_benchmark("paired")


def write_runs(root: Path, finals: dict[str, list[float]]) -> None:
    for arm, values in finals.items():
        for seed, final in enumerate(values):
            run = root / arm / f"seed_{seed}"
            run.mkdir(parents=True)
            result = {"experiment": arm, "seed": seed, "final_return": final, "n_queries": 100 * (seed + 1)}
            (run / "result.json").write_text(json.dumps({**result, "planner_seconds": 0.5}))
            (run / "eval.csv").write_text(f"timesteps,mean_return\n0,0\n1000,{final}\n")


def test_gain_share_and_costs(tmp_path, capsys, monkeypatch):
    paired = paired_module()
    write_runs(
        tmp_path, {"plain": [0.1, 0.2, 0.0], "gate20": [0.9, 0.6, 0.8], "gate05": [0.5, 0.6, 0.4], "rand05": [0.2, 0.3, 0.1]}
    )
    data = paired.load(tmp_path)
    share, low, high, n = paired.gain_share(data["gate05"], data["gate20"], data["plain"])
    assert n == 3 and share == pytest.approx(0.6) and low <= 0.6 <= high
    mean, half, n = paired.paired(data["gate05"], data["rand05"])
    assert (mean, n) == (pytest.approx(0.3), 3) and half == pytest.approx(0.0, abs=1e-9)
    monkeypatch.setattr(
        "sys.argv",
        ["paired.py", str(tmp_path), "--baseline", "plain", "--gain-share", "gate05:gate20", "--pairs", "gate05:rand05"],
    )
    paired.main()
    out = capsys.readouterr().out
    assert "| gate05 | 3 | 0.500 / 0.600 / 0.400 | 0.500 | +0.400" in out
    assert "| 200 | 0.5 |" in out, "mean expert calls and planner seconds per run"
    assert "gate05 keeps 60% of gate20's gain over plain" in out and "gate05 minus rand05: +0.300" in out
    assert np.isnan(paired.gain_share(data["plain"], data["plain"], data["plain"])[0]), "no gain to share"


def test_baseline_named_among_the_arms_is_one_row(tmp_path, capsys, monkeypatch):
    paired = paired_module()
    write_runs(tmp_path, {"plain": [0.1, 0.2], "gate20": [0.9, 0.6]})
    monkeypatch.setattr("sys.argv", ["paired.py", str(tmp_path), "--baseline", "plain", "--arms", "plain", "gate20"])
    paired.main()
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| plain |")]
    assert len(rows) == 1, rows
