"""``sb3-qmix train``: the README's main job, on a tiny budget."""

from __future__ import annotations

import pytest

from sb3_qmix import QMIX
from sb3_qmix.cli import main


def test_train_command_trains_evaluates_and_saves(tmp_path, capsys):
    code = main(
        ["train", "--policy", "MlpPolicy", "--total-timesteps", "1200", "--eval-episodes", "2", "--log-dir", str(tmp_path)]
    )
    assert code == 0
    out = capsys.readouterr().out
    assert "Final evaluation" in out and "Hungarian scripted" in out and "uniform random" in out
    model = QMIX.load(tmp_path / "model.zip")
    assert model.num_timesteps == 1200


def test_train_command_rejects_unknown_policy(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["train", "--policy", "CnnPolicy"])
    assert exc.value.code == 2
    assert "invalid choice" in capsys.readouterr().err
