"""``sb3-qmix train``: the README's main job, on a tiny budget."""

from __future__ import annotations

from pathlib import Path

import pytest

from sb3_qmix import QMIX
from sb3_qmix.cli import main

FAST_PRESET = Path(__file__).resolve().parent.parent / "examples" / "configs" / "fast_preset.yaml"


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


def test_train_fast_preset_config_decays_the_learning_rate_over_the_run(tmp_path):
    code = main(["train", str(FAST_PRESET), "--total-timesteps", "12800", "--log-dir", str(tmp_path),
                 "--eval-episodes", "1", "--set", "algorithm.learning_starts=3200", "algorithm.learning_rate.end=1e-4",
                 "eval.episodes=1", "policy_kwargs.hidden_dim=8"])  # fmt: skip
    assert code == 0
    model = QMIX.load(tmp_path / "model.zip")
    assert model.num_timesteps == 12800 and model.n_envs == 64 and model.target_update_interval == 16_000
    assert model.lr_schedule(1.0) == pytest.approx(2e-3) and model.lr_schedule(0.0) == pytest.approx(1e-4)
    # the run's last updates used the decayed rate, not the start
    assert model.policy.optimizer.param_groups[0]["lr"] < 2e-4


# ---------------------------------------------------------------------------------------------
# terminal output, the log dir, TensorBoard
# ---------------------------------------------------------------------------------------------

TINY_RUN = ["train", "--policy", "MlpPolicy", "--total-timesteps", "1000", "--eval-freq", "250", "--eval-episodes", "1",
            "--set", "eval.episodes=1", "algorithm.learning_starts=200", "policy_kwargs.hidden_dim=8"]  # fmt: skip


def test_train_with_progress_prints_one_line_per_evaluation_and_no_tables(tmp_path, capsys):
    assert main([*TINY_RUN, "--progress", "--log-dir", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "rollout/" not in out and "eval/" not in out, "no logger tables around the progress bar"
    evals = [line for line in out.splitlines() if line.startswith("eval at ")]
    assert len(evals) == 5 and evals[-1].startswith("eval at 1000 steps: return ")  # 0, 250, ..., 1000


def test_train_without_progress_prints_about_ten_tables(tmp_path, capsys):
    assert main([*TINY_RUN, "--log-dir", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    tables = out.count("| rollout/")
    assert 5 <= tables <= 11 and "| eval/" not in out  # 1000 steps = 40 episodes, a table every 4


def test_train_into_an_existing_log_dir_says_model_zip_is_replaced(tmp_path, capsys):
    (tmp_path / "model.zip").write_bytes(b"an earlier model")
    assert main([*TINY_RUN, "--total-timesteps", "300", "--log-dir", str(tmp_path)]) == 0
    assert f"{tmp_path / 'model.zip'} exists and is replaced" in capsys.readouterr().out


def test_train_without_tensorboard_says_so_once_with_the_install_command(tmp_path, capsys, monkeypatch):
    import sb3_qmix.experiments.tensorboard as tb

    monkeypatch.setattr(tb, "tensorboard_available", lambda: False)
    assert main([*TINY_RUN, "--total-timesteps", "300", "--log-dir", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert out.count("TensorBoard is not installed") == 1 and "pip install tensorboard" in out
    assert not list(tmp_path.glob("QMIX_*")), "no TensorBoard run folder"


def test_ctrl_c_during_train_saves_the_model_and_says_where(tmp_path, capsys, monkeypatch):
    real_train = QMIX.train
    calls = []

    def train_then_interrupt(self, *args, **kwargs):  # Ctrl-C at the third gradient step
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real_train(self, *args, **kwargs)

    monkeypatch.setattr(QMIX, "train", train_then_interrupt)
    argv = ["train", "--policy", "MlpPolicy", "--total-timesteps", "20000", "--eval-episodes", "1", "--log-dir", str(tmp_path)]
    assert main([*argv, "--progress"]) == 130
    captured = capsys.readouterr()
    path = tmp_path / "model.zip"
    assert f"model saved to {path}" in captured.out and "Traceback" not in captured.err
    model = QMIX.load(path)
    assert 0 < model.num_timesteps < 20000  # the steps trained so far were kept


def test_ctrl_c_during_benchmark_prints_one_line(tmp_path, capsys, monkeypatch):
    from sb3_qmix.commands import benchmark

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr("sb3_qmix.experiments.runner.run_suite", interrupted)
    (tmp_path / "a.yaml").write_text("policy: MlpPolicy\n")
    (tmp_path / "suite.yaml").write_text("experiments:\n  - config: a.yaml\n")
    assert main(["benchmark", str(tmp_path / "suite.yaml"), "--runs-dir", str(tmp_path / "runs")]) == 130
    assert capsys.readouterr().err.strip() == f"sb3-qmix benchmark: interrupted. {benchmark.INTERRUPTED}"
