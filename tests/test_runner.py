"""The benchmark runner: run folders, resuming an interrupted suite, parallel workers, a killed run."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from sb3_qmix.cli import main
from sb3_qmix.experiments import checkpoints
from sb3_qmix.experiments.checkpoints import latest_checkpoint
from sb3_qmix.experiments.evaluation import read_curve
from sb3_qmix.experiments.runner import run_suite
from sb3_qmix.experiments.suite import load_suite

# 8 VecSimpleSpread worlds x 25-step episodes: 200 env steps per episode boundary.
TINY = """
env: simple_spread_v3
policy: MlpPolicy
policy_kwargs: {{hidden_dim: 8}}
total_timesteps: {steps}
algorithm: {{learning_starts: 100, buffer_size: 2000, ensemble_size: 2}}
expert: {{planner: hungarian, target_query_rate: 0.2}}
eval: {{freq: 200, episodes: 2, final_episodes: 2}}
checkpoint: {{freq: {checkpoint}}}
"""


def make_suite(tmp_path: Path, steps: int = 600, checkpoint: int = 200, seeds: int = 2) -> Path:
    (tmp_path / "tiny.yaml").write_text(TINY.format(steps=steps, checkpoint=checkpoint))
    suite = tmp_path / "suite.yaml"
    suite.write_text(
        f"seeds: {seeds}\nexperiments:\n  - config: tiny.yaml\n  - name: no_expert\n    config: tiny.yaml\n"
        "    overrides: {expert: null, algorithm: {ensemble_size: 1}}\n"
    )
    return suite


def snapshot(run_dir: Path) -> tuple[int, str, str]:
    """Modification time of result.json and the contents of both files: they change if a run is redone."""
    result = run_dir / "result.json"
    return result.stat().st_mtime_ns, result.read_text(), (run_dir / "eval.csv").read_text()


def test_interrupted_suite_resumes_without_redoing_finished_runs(tmp_path, monkeypatch, capsys):
    suite_path = make_suite(tmp_path)
    runs = tmp_path / "runs"
    real_save = checkpoints.RunCheckpointCallback.save

    def interrupt_tiny_seed_1(self, *args, **kwargs):  # the suite is stopped right after tiny/seed_1's first checkpoint
        checkpoint = real_save(self, *args, **kwargs)
        if self.directory == runs / "tiny" / "seed_1" / "checkpoints":
            raise KeyboardInterrupt
        return checkpoint

    monkeypatch.setattr(checkpoints.RunCheckpointCallback, "save", interrupt_tiny_seed_1)
    with pytest.raises(KeyboardInterrupt):
        run_suite(load_suite(suite_path), runs, workers=1)
    monkeypatch.setattr(checkpoints.RunCheckpointCallback, "save", real_save)

    done = runs / "tiny" / "seed_0"
    interrupted = runs / "tiny" / "seed_1"
    assert (done / "result.json").is_file() and not (done / "checkpoints").exists()
    assert not (interrupted / "result.json").exists() and not (runs / "no_expert" / "seed_0").exists()
    checkpoint = latest_checkpoint(interrupted / "checkpoints")
    assert checkpoint is not None and checkpoint.num_timesteps == 200  # taken at the first episode boundary
    assert checkpoint.state["episode_boundary"] and checkpoint.state["expert"]["n_steps"] == 200
    curve_before = (interrupted / "eval.csv").read_text()
    assert [row["timesteps"] for row in read_curve(interrupted / "eval.csv")] == [0, 200]
    before = snapshot(done)

    # Every stored episode of the checkpoint's buffer is complete: no half episode to splice onto.
    from stable_baselines3.common.save_util import load_from_pkl

    buffer = load_from_pkl(checkpoint.buffer_path)
    assert buffer.size() == 200 and not ((buffer.lengths > 0) & ~buffer.complete).any()

    capsys.readouterr()
    assert main(["benchmark", str(suite_path), "--runs-dir", str(runs)]) == 0
    out = capsys.readouterr().out
    assert "tiny seed 0: done" in out and "tiny seed 1: resume from step 200" in out
    assert "3 trained, 1 already finished, 0 failed" in out  # tiny/seed_1 resumed, no_expert x2 new

    assert snapshot(done) == before  # the finished run was not redone
    result = json.loads((interrupted / "result.json").read_text())
    assert result["resumed_from"] == [200] and result["num_timesteps"] == 600
    assert result["n_steps"] == 600  # the expert's counters went on from the checkpoint
    rows = read_curve(interrupted / "eval.csv")
    assert [row["timesteps"] for row in rows] == [0, 200, 400, 600]
    assert (interrupted / "eval.csv").read_text().startswith(curve_before)  # rows up to the checkpoint kept as they were
    assert np.all(np.diff([row["wall_time"] for row in rows]) > 0)  # times go on from the checkpoint's
    assert not (interrupted / "checkpoints").exists()
    assert (runs / "no_expert" / "seed_1" / "result.json").is_file()
    refs = json.loads((runs / "tiny" / "references.json").read_text())
    assert refs["scripted"] > refs["random"]  # the Hungarian policy beats uniform random

    from sb3_qmix import QMIX

    assert QMIX.load(interrupted / "model.zip").num_timesteps == 600
    # Nothing left to do: a third call trains nothing.
    assert main(["benchmark", str(suite_path), "--runs-dir", str(runs)]) == 0
    assert "0 trained, 4 already finished" in capsys.readouterr().out


def test_failed_run_is_reported_and_the_others_finish(tmp_path, monkeypatch, capsys):
    suite_path = make_suite(tmp_path, steps=400, seeds=1)
    runs = tmp_path / "runs"
    from sb3_qmix.experiments import build

    real = build.make_model  # the runner imports it when a run starts

    def broken(config, **kwargs):
        if config.expert is not None:
            raise RuntimeError("broken on purpose")
        return real(config, **kwargs)

    monkeypatch.setattr(build, "make_model", broken)
    assert main(["benchmark", str(suite_path), "--runs-dir", str(runs)]) == 1
    out = capsys.readouterr().out
    assert "FAILED tiny seed 0: RuntimeError: broken on purpose" in out and "Run the same command again" in out
    assert "broken on purpose" in (runs / "tiny" / "seed_0" / "error.txt").read_text()
    assert (runs / "no_expert" / "seed_0" / "result.json").is_file()


def test_parallel_workers(tmp_path, capsys):
    suite_path = make_suite(tmp_path, steps=200, seeds=1)
    runs = tmp_path / "runs"
    assert main(["benchmark", str(suite_path), "--runs-dir", str(runs), "--workers", "2"]) == 0
    for experiment in ("tiny", "no_expert"):
        result = json.loads((runs / experiment / "seed_0" / "result.json").read_text())
        assert result["num_timesteps"] == 200 and result["experiment"] == experiment
        assert any((runs / experiment / "seed_0").glob("QMIX_1/events.out.tfevents.*"))  # TensorBoard
    assert "2 trained" in capsys.readouterr().out


def test_benchmark_bad_input_exit_codes(tmp_path, capsys):
    assert main(["benchmark", str(tmp_path / "missing.yaml")]) == 2
    assert "no such file" in capsys.readouterr().err
    suite_path = make_suite(tmp_path)
    assert main(["benchmark", str(suite_path), "--experiments", "nope", "--runs-dir", str(tmp_path / "r")]) == 2
    assert "no experiment named nope" in capsys.readouterr().err
    assert main(["benchmark", str(suite_path), "--workers", "0"]) == 2
    assert main(["benchmark", str(suite_path), "--dry-run", "--runs-dir", str(tmp_path / "r")]) == 0
    assert "tiny seed 1: new" in capsys.readouterr().out and not (tmp_path / "r").exists()


def test_benchmark_seeds_take_a_count_or_a_list(tmp_path, capsys):
    suite_path = make_suite(tmp_path)
    runs = ["--dry-run", "--runs-dir", str(tmp_path / "r"), "--experiments", "tiny"]
    assert main(["benchmark", str(suite_path), "--seeds", "3", *runs]) == 0
    assert [line.split(":")[0] for line in capsys.readouterr().out.splitlines()] == [f"tiny seed {s}" for s in (0, 1, 2)]
    assert main(["benchmark", str(suite_path), "--seeds", "4,2", *runs]) == 0
    assert [line.split(":")[0] for line in capsys.readouterr().out.splitlines()] == ["tiny seed 4", "tiny seed 2"]
    assert main(["benchmark", str(suite_path), "--seeds", "7,", *runs]) == 0
    assert capsys.readouterr().out.startswith("tiny seed 7: new")
    assert main(["benchmark", str(suite_path), "--seeds", "1,1", *runs]) == 2
    assert "lists a seed twice" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # argparse: a usage error, exit 2
        main(["benchmark", str(suite_path), "--seeds", "two", *runs])
    assert "expected a count such as 3 or a list such as 1,2" in capsys.readouterr().err


HOLD_LOCK = """
import sys, time
from sb3_qmix.experiments.run_lock import RunLock
with RunLock(sys.argv[1]):
    print("held", flush=True)
    time.sleep(600)
"""


def test_a_run_another_process_is_training_is_left_to_it(tmp_path, capsys):
    suite_path = make_suite(tmp_path, steps=200, seeds=1)
    runs = tmp_path / "runs"
    run_dir = runs / "tiny" / "seed_0"
    holder = subprocess.Popen([sys.executable, "-c", HOLD_LOCK, str(run_dir)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "held"
        assert main(["benchmark", str(suite_path), "--runs-dir", str(runs), "--dry-run"]) == 0
        assert f"tiny seed 0: running (pid {holder.pid} on " in capsys.readouterr().out
        assert main(["benchmark", str(suite_path), "--runs-dir", str(runs)]) == 0
        out = capsys.readouterr().out
        assert "tiny seed 0: left to the process training it" in out and f"pid {holder.pid}" in out
        assert "1 trained, 0 already finished, 0 failed, 1 left to the other process training them" in out
        assert not (run_dir / "result.json").exists() and not (run_dir / "error.txt").exists()
    finally:
        holder.kill()
        holder.wait()
    # The kernel dropped the killed holder's lock: nothing stale to delete.
    assert main(["benchmark", str(suite_path), "--runs-dir", str(runs)]) == 0
    assert (run_dir / "result.json").is_file() and "1 trained" in capsys.readouterr().out


@pytest.mark.slow  # two interpreter starts and a kill: ~20 s
def test_killed_benchmark_process_restarts_from_its_last_checkpoint(tmp_path):
    suite_path = make_suite(tmp_path, steps=6000, checkpoint=400, seeds=1)
    runs = tmp_path / "runs"
    command = [
        sys.executable,
        "-m",
        "sb3_qmix",
        "benchmark",
        str(suite_path),
        "--runs-dir",
        str(runs),
        "--experiments",
        "tiny",
    ]
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.time() + 120
    checkpoint = None
    while time.time() < deadline and checkpoint is None:
        time.sleep(0.2)
        checkpoint = latest_checkpoint(runs / "tiny" / "seed_0" / "checkpoints")
    os.killpg(process.pid, signal.SIGKILL)
    process.wait()
    assert checkpoint is not None, "no checkpoint within 120 s"
    assert not (runs / "tiny" / "seed_0" / "result.json").exists(), "the run finished before it was killed"
    killed_at = latest_checkpoint(runs / "tiny" / "seed_0" / "checkpoints").num_timesteps
    subprocess.run(command, check=True, stdout=subprocess.DEVNULL, timeout=600)
    result = json.loads((runs / "tiny" / "seed_0" / "result.json").read_text())
    assert result["resumed_from"] == [killed_at] and result["num_timesteps"] == 6000
    steps = [row["timesteps"] for row in read_curve(runs / "tiny" / "seed_0" / "eval.csv")]
    assert steps == sorted(set(steps)) and steps[-1] == 6000


def test_changed_config_of_a_checkpointed_run_is_an_error(tmp_path, monkeypatch, capsys):
    suite_path = make_suite(tmp_path, seeds=1)
    runs = tmp_path / "runs"
    real_save = checkpoints.RunCheckpointCallback.save

    def interrupt(self, *args, **kwargs):
        real_save(self, *args, **kwargs)
        raise KeyboardInterrupt

    monkeypatch.setattr(checkpoints.RunCheckpointCallback, "save", interrupt)
    with pytest.raises(KeyboardInterrupt):
        run_suite(load_suite(suite_path), runs, workers=1)
    monkeypatch.setattr(checkpoints.RunCheckpointCallback, "save", real_save)
    # A longer budget than the checkpointed run had: refused, not mixed into it.
    assert main(["benchmark", str(suite_path), "--runs-dir", str(runs), "--total-timesteps", "800"]) == 1
    assert "checkpoint was made with another config" in (runs / "tiny" / "seed_0" / "error.txt").read_text()
    assert main(["benchmark", str(suite_path), "--runs-dir", str(runs)]) == 0  # the same config resumes
    assert json.loads((runs / "tiny" / "seed_0" / "result.json").read_text())["resumed_from"] == [200]


def interrupt_after(monkeypatch, n_saves: int) -> None:
    """Stop the suite (KeyboardInterrupt) right after the ``n_saves``-th checkpoint of any run."""
    real_save = checkpoints.RunCheckpointCallback.save

    def save(self, *args, **kwargs):
        checkpoint = real_save(self, *args, **kwargs)
        if self.n_saved >= n_saves:
            raise KeyboardInterrupt
        return checkpoint

    monkeypatch.setattr(checkpoints.RunCheckpointCallback, "save", save)


def one_run_suite(tmp_path: Path, extra: str = "") -> Path:
    (tmp_path / "tiny.yaml").write_text(TINY.format(steps=600, checkpoint=200) + extra)
    (tmp_path / "suite.yaml").write_text("seeds: 1\nexperiments:\n  - config: tiny.yaml\n")
    return tmp_path / "suite.yaml"


def test_checkpoint_without_replay_buffer_refills_it_before_training(tmp_path, monkeypatch, capsys):
    # Training every 5 vector steps: the first rollout after the resume ends before any episode does.
    suite_path = one_run_suite(
        tmp_path,
        "algorithm: {learning_starts: 200, buffer_size: 2000, ensemble_size: 2, train_freq: [5, step]}\n"
        "checkpoint: {freq: 200, replay_buffer: false}\n",
    )
    runs = tmp_path / "runs"
    with monkeypatch.context() as patch:
        interrupt_after(patch, 1)
        with pytest.raises(KeyboardInterrupt):
            run_suite(load_suite(suite_path), runs, workers=1)
    checkpoint = latest_checkpoint(runs / "tiny" / "seed_0" / "checkpoints")
    assert checkpoint is not None and checkpoint.buffer_path is None
    from sb3_qmix import QMIX

    at_checkpoint = QMIX.load(checkpoint.model_path)
    # Before the refill, the first train() after the resume sampled an empty buffer and the run failed.
    assert main(["benchmark", str(suite_path), "--runs-dir", str(runs)]) == 0
    out = capsys.readouterr().out
    assert "the checkpoint has no replay buffer" in out and "1 trained, 0 already finished, 0 failed" in out
    result = json.loads((runs / "tiny" / "seed_0" / "result.json").read_text())
    assert result["resumed_from"] == [200] and result["num_timesteps"] == 600
    model = QMIX.load(runs / "tiny" / "seed_0" / "model.zip")
    assert model._n_updates > at_checkpoint._n_updates  # training went on once the buffer was refilled
    assert model.gradient_steps == at_checkpoint.gradient_steps > 0  # not left at 0


def test_unreadable_checkpoint_falls_back_to_the_previous_one(tmp_path, monkeypatch, capsys):
    suite_path = one_run_suite(tmp_path)
    runs = tmp_path / "runs"
    with monkeypatch.context() as patch:
        interrupt_after(patch, 2)
        with pytest.raises(KeyboardInterrupt):
            run_suite(load_suite(suite_path), runs, workers=1)
    found = checkpoints.all_checkpoints(runs / "tiny" / "seed_0" / "checkpoints")
    assert [c.num_timesteps for c in found] == [400, 200]  # the previous one is kept
    found[0].model_path.write_bytes(b"not a zip")
    assert main(["benchmark", str(suite_path), "--runs-dir", str(runs)]) == 0
    assert "unreadable checkpoint" in capsys.readouterr().out
    assert json.loads((runs / "tiny" / "seed_0" / "result.json").read_text())["resumed_from"] == [200]


def test_no_readable_checkpoint_names_the_folders_to_delete(tmp_path, monkeypatch, capsys):
    suite_path = one_run_suite(tmp_path)
    runs = tmp_path / "runs"
    with monkeypatch.context() as patch:
        interrupt_after(patch, 1)
        with pytest.raises(KeyboardInterrupt):
            run_suite(load_suite(suite_path), runs, workers=1)
    checkpoint = latest_checkpoint(runs / "tiny" / "seed_0" / "checkpoints")
    checkpoint.model_path.write_bytes(b"not a zip")
    assert main(["benchmark", str(suite_path), "--runs-dir", str(runs)]) == 1
    out = capsys.readouterr().out
    assert f"Fix: delete {checkpoint.path}" in out


def test_references_without_a_scripted_return_are_measured_again(tmp_path, monkeypatch):
    """A references.json written before the env had a scripted policy is refreshed; a complete one is reused."""
    from sb3_qmix.experiments import evaluation
    from sb3_qmix.experiments.config import config_from_dict
    from sb3_qmix.experiments.runner import ensure_references

    config = config_from_dict({"env": "simple_spread_v3", "total_timesteps": 100})
    calls = []

    def measured(*args):
        calls.append(args)
        return {"random": -80.0, "scripted": -30.0}

    monkeypatch.setattr(evaluation, "reference_returns", measured)
    path = tmp_path / "references.json"
    path.write_text(json.dumps({"env": config.env_key(), "random": -81.0, "scripted": None}))
    assert ensure_references(config, tmp_path, {})["scripted"] == -30.0 and len(calls) == 1
    assert json.loads(path.read_text())["scripted"] == -30.0
    assert ensure_references(config, tmp_path, {})["scripted"] == -30.0 and len(calls) == 1  # reused now
