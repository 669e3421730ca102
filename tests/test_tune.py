"""sb3-qmix tune: the search space validated with the config, pruning on the evaluation curve, resume, best.yaml."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from sb3_qmix.cli import main
from sb3_qmix.experiments.config import ConfigError, load_config

sys.path.insert(0, str(Path(__file__).resolve().parent))
from ray_cluster import local_ray_cluster  # noqa: E402

optuna = pytest.importorskip("optuna", reason="needs Optuna: pip install 'sb3_qmix[optuna]'")

# 8 VecSimpleSpread worlds x 25-step episodes: 200 env steps per evaluation point.
TINY = """
env: simple_spread_v3
policy: MlpPolicy
policy_kwargs: {{hidden_dim: 8}}
total_timesteps: {steps}
algorithm: {{learning_starts: 100, buffer_size: 2000}}
eval: {{freq: 200, episodes: 2, final_episodes: 2}}
tune:
  search_space:
    algorithm.learning_rate: {{low: 1.0e-4, high: 1.0e-2, log: true}}
    algorithm.batch_size: [8, 16]
    policy_kwargs.hidden_dim: {{low: 8, high: 16, step: 8}}
  sampler: random
  n_startup_trials: {startup}
  n_warmup_steps: 200
"""


def write(tmp_path: Path, steps: int = 400, startup: int = 1, name: str = "tiny.yaml") -> Path:
    path = tmp_path / name
    path.write_text(TINY.format(steps=steps, startup=startup))
    return path


# ---------------------------------------------------------------------------------------------- the search space


def test_search_space_is_validated_with_the_config(tmp_path):
    config = load_config(write(tmp_path))
    space = config.tune.search_space
    assert space["algorithm.learning_rate"].kind == "float" and space["algorithm.learning_rate"].log
    assert space["algorithm.batch_size"].choices == [8, 16]
    assert (space["policy_kwargs.hidden_dim"].kind, space["policy_kwargs.hidden_dim"].step) == ("int", 8)
    again = load_config(write(tmp_path, name="again.yaml"))
    assert again.to_dict()["tune"] == config.to_dict()["tune"]  # the block survives a round trip


@pytest.mark.parametrize(
    ("change", "pattern"),
    [
        (
            ("algorithm.learning_rate", "algorithm.learning_rat"),
            r"in 'tune\.search_space' \(algorithm\.learning_rat: 0\.0001\): unknown key 'algorithm\.learning_rat'\. "
            r"Did you mean 'learning_rate'\?",
        ),
        (("policy_kwargs.hidden_dim", "policy_kwargs.embed_dim"), r"'embed_dim' is an argument of AttnPolicy"),
        (("[8, 16]", "[8, lots]"), r"'algorithm\.batch_size' must be an integer, got 'lots'"),
        (("sampler: random", "sampler: tpee"), r"'tune\.sampler' must be one of tpe, random.*Did you mean 'tpe'"),
        (("n_warmup_steps", "n_warmup_step"), r"unknown key 'tune\.n_warmup_step'\. Did you mean 'n_warmup_steps'"),
        (("log: true", "lg: true"), r"unknown key 'tune\.search_space\.algorithm\.learning_rate\.lg'\. Did you mean 'log'"),
        (("low: 1.0e-4", "low: 0.0"), r"a log range needs 'low' > 0"),
        (("low: 8, high: 16", "low: 16, high: 8"), r"'low' must be below 'high'"),
        (("algorithm.batch_size: [8, 16]", "tune.sampler: [tpe]"), r"cannot vary 'tune\.sampler'"),
        (("algorithm.batch_size: [8, 16]", "algorithm.batch_size: 8"), r"must be a range .* or a list of choices"),
    ],
)
def test_bad_search_space_names_the_key(tmp_path, change, pattern):
    path = write(tmp_path)
    path.write_text(path.read_text().replace(*change))
    with pytest.raises(ConfigError, match=pattern) as exc:
        load_config(path)
    assert str(path) in str(exc.value)


def test_train_and_benchmark_accept_a_config_with_a_tune_block(tmp_path, capsys):
    import json

    config = write(tmp_path, steps=200)
    log = tmp_path / "train"
    assert main(["train", str(config), "--eval-episodes", "1", "--log-dir", str(log)]) == 0  # the tune block is ignored
    assert (log / "model.zip").is_file()
    (tmp_path / "suite.yaml").write_text("seeds: 1\nexperiments:\n  - config: tiny.yaml\n")
    runs = tmp_path / "runs"
    assert main(["benchmark", str(tmp_path / "suite.yaml"), "--runs-dir", str(runs)]) == 0
    assert json.loads((runs / "tiny" / "seed_0" / "result.json").read_text())["num_timesteps"] == 200
    assert "1 trained, 0 already finished, 0 failed" in capsys.readouterr().out


# ---------------------------------------------------------------------------------------------- trials


def test_trial_is_pruned_through_the_evaluation_curve(tmp_path):
    from sb3_qmix.experiments.tuning import TrialJob, default_storage, make_pruner, run_trial

    config = load_config(write(tmp_path, steps=2000))
    storage = default_storage(tmp_path)
    study = optuna.create_study(study_name="s", storage=storage, direction="maximize")
    # An earlier trial that returned 0 at every evaluation: the median any real curve falls below.
    study.add_trial(
        optuna.trial.create_trial(value=0.0, intermediate_values={0: 0.0, 200: 0.0, 400: 0.0}, params={}, distributions={})
    )
    trial = study.ask()
    params = config.tune.suggest(trial)
    job = TrialJob(storage, "s", trial._trial_id, trial.number, params, config, config.tune, str(tmp_path / "trial"))
    assert make_pruner(config.tune, 2000).__class__.__name__ == "MedianPruner"
    outcome = run_trial(job)
    assert outcome.state == "pruned"
    assert outcome.step < 400  # stopped right after the step-200 point (warm-up 200): not trained to 2000
    reported = study.trials[trial.number].intermediate_values
    assert sorted(reported) == [0, 200] and all(v < 0 for v in reported.values())  # the curve went to the study


def test_tune_without_optuna_or_search_space_is_a_clear_error(tmp_path, monkeypatch, capsys):
    plain = tmp_path / "plain.yaml"
    plain.write_text("policy: MlpPolicy\ntotal_timesteps: 200\n")
    assert main(["tune", str(plain), "--trials", "1", "--out-dir", str(tmp_path / "o")]) == 2
    assert "no 'tune' block" in capsys.readouterr().err
    monkeypatch.setitem(sys.modules, "optuna", None)
    assert main(["tune", str(write(tmp_path)), "--trials", "1", "--out-dir", str(tmp_path / "o")]) == 1
    assert "pip install 'sb3_qmix[optuna]'" in capsys.readouterr().err


def test_journal_storage_for_studies_shared_between_machines(tmp_path, capsys):
    from optuna.storages import JournalStorage

    from sb3_qmix.experiments.tuning import default_storage, open_storage

    assert default_storage(tmp_path, "ray") == str(tmp_path / "study.log")  # Ray's default: a journal, not sqlite
    assert default_storage(tmp_path).startswith("sqlite:///")
    journal = tmp_path / "shared" / "study.log"
    command = ["tune", str(write(tmp_path, steps=200)), "--trials", "1", "--out-dir", str(tmp_path / "o")]
    assert main([*command, "--storage", str(journal)]) == 0
    assert isinstance(open_storage(str(journal)), JournalStorage) and journal.is_file()
    study = optuna.load_study(study_name="tiny", storage=open_storage(str(journal)))
    assert [t.state.name for t in study.trials] == ["COMPLETE"] and not (tmp_path / "o" / "study.db").exists()


@pytest.mark.slow  # four tiny trials and a short training: 30 s here, minutes on a busy machine
def test_interrupted_study_resumes_and_best_config_trains(tmp_path, monkeypatch, capsys):
    from sb3_qmix.experiments import tuning

    config_path = write(tmp_path)
    out = tmp_path / "study"
    command = ["tune", str(config_path), "--trials", "3", "--out-dir", str(out)]
    real_evaluate = tuning.TrialEvalCallback._evaluate

    def interrupt_trial_1(self):  # Ctrl-C in the middle of the second trial
        real_evaluate(self)
        if self.trial.number == 1 and self.num_timesteps >= 200:
            raise KeyboardInterrupt

    monkeypatch.setattr(tuning.TrialEvalCallback, "_evaluate", interrupt_trial_1)
    assert main(command) == 130
    assert capsys.readouterr().err.strip().splitlines() == [
        "sb3-qmix tune: interrupted. Run the same command again to resume the study: the trial that was running is "
        "queued again."
    ]  # one line, no traceback
    monkeypatch.setattr(tuning.TrialEvalCallback, "_evaluate", real_evaluate)
    storage = f"sqlite:///{out / 'study.db'}"
    study = optuna.load_study(study_name="tiny", storage=storage)
    states = [t.state.name for t in study.trials]
    assert states == ["COMPLETE", "RUNNING"]  # the interrupted trial is left running in the storage
    interrupted_params = study.trials[1].params

    capsys.readouterr()
    assert main(command) == 0
    text = capsys.readouterr().out
    assert "trial 1: interrupted, queued again" in text and "the study has 3 finished of 3" in text
    study = optuna.load_study(study_name="tiny", storage=storage)
    trials = study.trials
    assert len(trials) == 4 and trials[1].state.name == "FAIL"  # trial 0 was not redone
    retry = trials[2]
    assert retry.user_attrs["retry_of"] == 1 and retry.params == interrupted_params  # the interrupted values, again
    assert all(t.state.name in ("COMPLETE", "PRUNED") for t in (trials[0], trials[2], trials[3]))
    assert trials[3].params != trials[0].params  # the resumed sampler does not draw trial 0's values again

    # The best config: the tuned values in place, no tune block, and `sb3-qmix train` takes it.
    best = out / "best.yaml"
    tuned = load_config(best)
    assert tuned.tune is None and tuned.name == "tiny_best"
    assert tuned.algorithm["learning_rate"] == study.best_params["algorithm.learning_rate"]
    assert tuned.policy_kwargs["hidden_dim"] == study.best_params["policy_kwargs.hidden_dim"]
    run = ["train", str(best), "--total-timesteps", "200", "--eval-episodes", "1", "--log-dir", str(tmp_path / "train")]
    assert main(run) == 0
    assert (tmp_path / "train" / "model.zip").is_file()
    assert main(command) == 0  # a finished study: nothing to run
    assert "0 trials run now" in capsys.readouterr().out


@pytest.mark.slow  # a Ray cluster starts (~10 s), then two tiny trials
def test_tune_on_a_ray_cluster(tmp_path, monkeypatch, capsys):
    out = tmp_path / "study"
    with local_ray_cluster(monkeypatch):
        command = ["tune", str(write(tmp_path, startup=2)), "--trials", "2", "--out-dir", str(out), "--launcher", "ray"]
        assert main(command) == 0
    assert "2 trials run now (2 complete" in capsys.readouterr().out  # both ran as tasks, at once, reporting to the storage
    from sb3_qmix.experiments.tuning import open_storage

    study = optuna.load_study(study_name="tiny", storage=open_storage(str(out / "study.log")))  # Ray's default
    assert [t.state.name for t in study.trials] == ["COMPLETE", "COMPLETE"]
    assert all(sorted(t.intermediate_values) == [0, 200, 400] for t in study.trials)
    assert load_config(out / "best.yaml").tune is None
