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


def test_train_command_with_config_and_overrides(tmp_path, capsys):
    config = tmp_path / "exp.yaml"
    config.write_text(
        "env: simple_spread_v3\npolicy: RnnPolicy\npolicy_kwargs: {rnn_type: lstm, hidden_dim: 8}\ntotal_timesteps: 100000\n"
        "algorithm: {learning_starts: 100, buffer_size: 2000, ensemble_size: 2}\n"
        "expert: {planner: hungarian, target_query_rate: 0.2}\neval: {freq: 200, episodes: 1, final_episodes: 1}\n"
    )
    code = main(["train", str(config), "--total-timesteps", "400", "--seed", "3", "--log-dir", str(tmp_path / "log"),
                 "--set", "algorithm.learning_rate=5e-4", "policy_kwargs.hidden_dim=4"])  # fmt: skip
    assert code == 0
    out = capsys.readouterr().out
    assert "Training QMIX RnnPolicy on simple_spread_v3 for 400 steps (8 envs) with the hungarian expert" in out
    assert "Expert queries:" in out and "Final evaluation, team return over 1 episodes" in out
    model = QMIX.load(tmp_path / "log" / "model.zip")
    assert model.num_timesteps == 400 and model.seed == 3 and model.learning_rate == 5e-4
    assert model.policy_kwargs["rnn_type"] == "lstm" and model.policy_kwargs["hidden_dim"] == 4
    steps = [line.split(",")[0] for line in (tmp_path / "log" / "eval.csv").read_text().splitlines()[1:]]
    assert steps == ["0", "200", "400"]
