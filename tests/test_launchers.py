"""Launchers of the benchmark runner: the local default, and Ray (a fake without a cluster; a real local cluster, slow)."""

from __future__ import annotations

import concurrent.futures
import json
import os
import sys
import threading
import time
import types
from pathlib import Path

import pytest

from sb3_qmix.cli import main
from sb3_qmix.experiments.launchers import LocalLauncher, RayLauncher, gpus_of, make_launcher
from sb3_qmix.experiments.runner import run_suite
from sb3_qmix.experiments.settings import ExperimentConfig
from sb3_qmix.experiments.suite import load_suite

sys.path.insert(0, str(Path(__file__).resolve().parent))
from ray_cluster import local_ray_cluster  # noqa: E402
from test_runner import make_suite  # noqa: E402

#: what differs between two runs of the same seed: clocks
CLOCKS = {"wall_time", "train_time", "finished", "planner_seconds"}


def figures(runs: Path, experiment: str, seed: int = 0) -> dict:
    result = json.loads((runs / experiment / f"seed_{seed}" / "result.json").read_text())
    return {k: v for k, v in result.items() if k not in CLOCKS}


# ---------------------------------------------------------------------------------------------- without a cluster


def test_ray_launcher_without_ray_names_the_install_command(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    suite = make_suite(tmp_path, seeds=1)
    assert main(["benchmark", str(suite), "--runs-dir", str(tmp_path / "runs"), "--launcher", "ray"]) == 1
    err = capsys.readouterr().err
    assert "needs Ray" in err and "pip install 'sb3_qmix[ray]'" in err
    assert not (tmp_path / "runs" / "tiny" / "seed_0" / "result.json").exists()


def test_address_without_ray_launcher_is_bad_input(tmp_path, capsys):
    suite = make_suite(tmp_path, seeds=1)
    assert main(["benchmark", str(suite), "--runs-dir", str(tmp_path / "r"), "--address", "auto"]) == 2
    assert "--launcher ray" in capsys.readouterr().err
    with pytest.raises(ValueError, match="unknown launcher 'slurm'"):
        make_launcher("slurm")


def test_local_launcher_takes_jobs_as_it_goes():
    seen: list[str] = []

    def jobs():
        for job in (1, 2, 3):
            seen.append(f"take {job}")
            yield job

    results = []
    for job, value in LocalLauncher(workers=1).map(lambda x: x * 10, jobs(), meanwhile=lambda: seen.append("meanwhile")):
        results.append((job, value))
        seen.append(f"got {job}")
    assert results == [(1, 10), (2, 20), (3, 30)]
    # the next job is taken only after the previous result was handled: callers may decide it from the results
    assert seen == ["meanwhile", "take 1", "got 1", "take 2", "got 2", "take 3", "got 3"]


def test_a_run_asks_for_a_gpu_only_with_a_cuda_device():
    assert gpus_of(ExperimentConfig()) == 0.0
    assert gpus_of(ExperimentConfig(algorithm={"device": "cuda"})) == 1.0
    assert gpus_of(ExperimentConfig(algorithm={"device": "cuda:1"})) == 1.0
    assert gpus_of(ExperimentConfig(algorithm={"device": "cpu"})) == 0.0


class FakeRayError(Exception):
    pass


class FakeRay(types.ModuleType):
    """Ray's task API on a thread pool in this process: tasks run at once, finish in any order, can be cancelled.

    Records each task's options, how many tasks ran at once, and the cancelled refs; tasks of
    ``lost`` experiments die for good.
    """

    def __init__(self, lost: tuple[str, ...] = (), cpus: int = 2) -> None:
        super().__init__("ray")
        self.exceptions = types.SimpleNamespace(RayError=FakeRayError)
        self.options: list[dict] = []
        self.lost = lost
        self.cpus = cpus
        self.pool = concurrent.futures.ThreadPoolExecutor(8)
        self.lock = threading.Lock()
        self.running = 0
        self.max_running = 0
        self.cancelled: list[concurrent.futures.Future] = []

    def is_initialized(self) -> bool:
        return True

    def cluster_resources(self) -> dict:
        return {"CPU": float(self.cpus)}

    def _run(self, fn, args):
        with self.lock:
            self.running += 1
            self.max_running = max(self.max_running, self.running)
        try:
            job = args[1]
            if getattr(job, "experiment", None) in self.lost:
                raise FakeRayError("the worker died 4 times")
            return fn(*args)
        finally:
            with self.lock:
                self.running -= 1

    def remote(self, fn):
        fake = self

        class Task:
            def options(self, **options):
                fake.options.append(options)
                return self

            def remote(self, *args):
                return fake.pool.submit(fake._run, fn, args)

        return Task()

    def wait(self, refs, num_returns=1):
        done, _ = concurrent.futures.wait(refs, return_when=concurrent.futures.FIRST_COMPLETED)
        ready = [ref for ref in refs if ref in done][:num_returns]
        return ready, [ref for ref in refs if ref not in ready]

    def get(self, ref):
        return ref.result()

    def cancel(self, ref, force=False):
        self.cancelled.append(ref)
        ref.cancel()


def sleep_then_return(job: tuple[str, float]) -> str:
    time.sleep(job[1])
    return job[0]


def test_ray_launcher_runs_tasks_at_once_in_completion_order_and_cancels_on_ctrl_c(monkeypatch):
    fake = FakeRay(cpus=2)
    monkeypatch.setitem(sys.modules, "ray", fake)
    jobs = [("slow", 0.5), ("fast", 0.05), ("next", 0.05), ("last", 0.05)]
    order = [value for _, value in RayLauncher().map(sleep_then_return, jobs)]
    assert fake.max_running == 2, "two tasks ran at once: the cluster's 2 CPUs"
    assert order.index("slow") > order.index("fast"), "results come as tasks finish, not in submission order"
    assert sorted(order) == sorted(name for name, _ in jobs)

    # --workers caps the tasks in flight below the cluster's CPUs.
    fake = FakeRay(cpus=4)
    monkeypatch.setitem(sys.modules, "ray", fake)
    assert len(list(make_launcher("ray", workers=1).map(sleep_then_return, jobs))) == 4
    assert fake.max_running == 1
    with pytest.raises(ValueError, match="--workers"):
        make_launcher("ray", workers=0)

    # Ctrl-C while tasks run: the tasks still in flight are cancelled, no further job is taken.
    fake = FakeRay(cpus=2)
    monkeypatch.setitem(sys.modules, "ray", fake)
    taken: list[str] = []

    def tracked():
        for job in [("long", 2.0), ("quick", 0.05), ("never", 0.05)]:
            taken.append(job[0])
            yield job

    with pytest.raises(KeyboardInterrupt):
        for _, value in RayLauncher().map(sleep_then_return, tracked()):
            assert value == "quick"
            raise KeyboardInterrupt
    assert taken == ["long", "quick"], "the next job is taken only after the last result was handled"
    assert len(fake.cancelled) == 1 and not fake.cancelled[0].done(), "the long task, still running, was cancelled"
    fake.pool.shutdown(wait=True)


def test_ray_launcher_logic_with_a_fake_ray(tmp_path, monkeypatch, capsys):
    fake = FakeRay(lost=("no_expert",))
    monkeypatch.setitem(sys.modules, "ray", fake)
    suite_path = make_suite(tmp_path, steps=200, seeds=1)
    # One task at a time (--workers 1): the runs share this process and its random generators.
    argv = ["benchmark", str(suite_path), "--runs-dir", str(tmp_path / "ray"), "--launcher", "ray", "--workers", "1"]
    assert main(argv) == 1
    assert "FAILED no_expert seed 0: FakeRayError: the worker died 4 times" in capsys.readouterr().out
    assert isinstance(make_launcher("ray"), RayLauncher)
    assert [o["num_cpus"] for o in fake.options] == [1, 1] and [o["num_gpus"] for o in fake.options] == [0.0, 0.0]
    assert all(o["max_retries"] == 3 for o in fake.options) and fake.max_running == 1  # --workers 1 is honoured
    # The run that came back has the figures of the same run trained locally.
    run_suite(load_suite(suite_path), tmp_path / "local", experiments=["tiny"])
    assert figures(tmp_path / "ray", "tiny") == figures(tmp_path / "local", "tiny")
    fake.pool.shutdown(wait=True)


# ---------------------------------------------------------------------------------------------- a real cluster

KILLED = """
env: killing_env:simple_spread
env_kwargs: {{N: 3, checkpoints: {checkpoints}, marker: {marker}}}
policy: MlpPolicy
policy_kwargs: {{hidden_dim: 8}}
total_timesteps: 600
algorithm: {{learning_starts: 100, buffer_size: 2000}}
eval: {{freq: 200, episodes: 2, final_episodes: 2}}
checkpoint: {{freq: 200}}
"""


@pytest.mark.slow  # a Ray cluster starts (~10 s), then five tiny runs
def test_ray_cluster_gives_the_local_figures_and_redoes_a_killed_worker(tmp_path, monkeypatch, capsys):
    runs = tmp_path / "runs"
    marker = tmp_path / "killed.pid"
    suite_path = make_suite(tmp_path, steps=400, seeds=1)
    (tmp_path / "killed.yaml").write_text(KILLED.format(checkpoints=runs / "killed" / "seed_0" / "checkpoints", marker=marker))
    with open(suite_path, "a") as f:
        f.write("  - config: killed.yaml\n")
    with local_ray_cluster(monkeypatch):  # its workers import the killing env from this folder
        assert main(["benchmark", str(suite_path), "--runs-dir", str(runs), "--launcher", "ray"]) == 0
        out = capsys.readouterr().out
        assert "3 trained, 0 already finished, 0 failed" in out
        # Run again: everything is finished, nothing is trained.
        assert main(["benchmark", str(suite_path), "--runs-dir", str(runs), "--launcher", "ray"]) == 0
        assert "0 trained, 3 already finished" in capsys.readouterr().out
    # The killed run's worker died after its first checkpoint; Ray ran the task again, which resumed from it.
    assert marker.is_file() and int(marker.read_text()) != os.getpid()
    killed = figures(runs, "killed")
    assert killed["resumed_from"] == [200] and killed["num_timesteps"] == 600
    # Same seeds, same figures as the local launcher.
    local = tmp_path / "local"
    assert main(["benchmark", str(suite_path), "--runs-dir", str(local), "--experiments", "tiny", "no_expert"]) == 0
    for experiment in ("tiny", "no_expert"):
        assert figures(runs, experiment) == figures(local, experiment)
