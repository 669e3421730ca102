"""The benchmark runner: every (experiment, seed) of a suite, in parallel worker processes, resumable.

Layout of a runs folder::

    RUNS_DIR/<experiment>/references.json    random and scripted returns of the env (once per env config)
    RUNS_DIR/<experiment>/seed_<n>/config.yaml   the run's config (seed set)
                                   eval.csv      the evaluation curve (see sb3_qmix.experiments.evaluation)
                                   QMIX_1/       TensorBoard events (when tensorboard is installed)
                                   checkpoints/step_<steps>/   the latest checkpoint (deleted when the run ends)
                                   model.zip     the trained model
                                   result.json   the summary, written last: a run with it is finished
                                   error.txt     the traceback of a run that failed

Resuming: ``run_suite`` skips runs that have ``result.json``; a run without it restarts from its
latest checkpoint (``QMIX.load`` + ``load_replay_buffer`` + ``learn(remaining,
reset_num_timesteps=False)``), or from scratch when it has none. What a restart keeps: the
model and its optimizers, the replay buffer, ``num_timesteps`` (so epsilon and the other
schedules go on), the expert's counters (queries, expert steps, plans, failures: the query rate
goes on) and adaptive threshold (``ExpertExplorationCallback.state_dict``), wall and training
time, the evaluation curve up to the checkpoint, the TensorBoard run. What restarts: the
training envs (reset, seeded with ``seed + num_timesteps``), open expert plans, and the random
generators' streams, so a resumed run is not bit-identical to an uninterrupted one.

A checkpoint saved without its replay buffer (``checkpoint.replay_buffer: false``) resumes with
an empty one: training waits until the loaded policy has collected ``learning_starts``
transitions again (:class:`~sb3_qmix.experiments.refill.RefillBufferCallback`). A checkpoint
that cannot be read back is renamed ``broken_step_*`` and the previous one (checkpoints keep
one fallback) is loaded instead; when none can be read, the error names the folders to delete.
"""

from __future__ import annotations

import datetime
import json
import os
import shutil
import time
import traceback
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sb3_qmix.experiments.config import ConfigError, ExperimentConfig, read_yaml, save_config
from sb3_qmix.experiments.suite import Suite
from sb3_qmix.experiments.tensorboard import tensorboard_available

RESULT_FILE = "result.json"
REFERENCES_FILE = "references.json"


@dataclass
class RunJob:
    """One run: an experiment's config with its seed, and its folder.

    :param experiment: experiment name.
    :param seed: the run's seed (already set in ``config``).
    :param config: the run's config.
    :param run_dir: the run's folder.
    :param threads: torch threads in the worker.
    :param verbose: 1 prints evaluations and checkpoints.
    """

    experiment: str
    seed: int
    config: ExperimentConfig
    run_dir: str
    threads: int = 1
    verbose: int = 0


@dataclass
class RunOutcome:
    """What happened to a run in :func:`run_suite`.

    :param experiment: experiment name.
    :param seed: seed.
    :param status: ``"skipped"`` (finished before), ``"done"`` (finished now), ``"failed"``, or
        ``"busy"`` (another process is training it: its ``run.lock`` is held, see
        :mod:`~sb3_qmix.experiments.run_lock`).
    :param result: the contents of ``result.json`` (finished runs).
    :param error: the error message (failed runs).
    """

    experiment: str
    seed: int
    status: str
    result: dict[str, Any] | None = None
    error: str | None = None


@dataclass
class SuiteOutcome:
    """:param runs: one outcome per run, in suite order.  :param wall_time: seconds the suite took."""

    runs: list[RunOutcome] = field(default_factory=list)
    wall_time: float = 0.0

    @property
    def failed(self) -> list[RunOutcome]:
        """The runs that failed."""
        return [r for r in self.runs if r.status == "failed"]


def run_dir_of(runs_dir: str | os.PathLike[str], experiment: str, seed: int) -> Path:
    """:return: the folder of one run: ``runs_dir/<experiment>/seed_<seed>``."""
    return Path(runs_dir) / experiment / f"seed_{seed}"


def run_status(run_dir: str | os.PathLike[str]) -> str:
    """:return: ``"done"``, ``"running (pid N on HOST)"``, ``"resume from step N"`` or ``"new"``."""
    from sb3_qmix.experiments.checkpoints import latest_checkpoint
    from sb3_qmix.experiments.run_lock import run_holder

    run_dir = Path(run_dir)
    if (run_dir / RESULT_FILE).is_file():
        return "done"
    holder = run_holder(run_dir)
    if holder is not None:
        return f"running ({holder})"
    checkpoint = latest_checkpoint(run_dir / "checkpoints")
    return f"resume from step {checkpoint.num_timesteps}" if checkpoint is not None else "new"


def _write_json(data: Any, path: Path) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2))
    os.replace(tmp, path)


# ---------------------------------------------------------------------------------------------
# one run (in a worker process or a Ray task, or in this one with workers=1)
# ---------------------------------------------------------------------------------------------


def _expert_counters() -> tuple[str, ...]:
    """The expert's counters a result.json reports (its adaptive-threshold state stays in the checkpoints)."""
    from sb3_qmix.expert import ExpertExplorationCallback

    return (*ExpertExplorationCallback.COUNTERS, "planner_seconds")


def train_run(job: RunJob) -> RunOutcome:
    """Train one run to its end (resuming from its latest checkpoint) and write ``result.json``.

    Errors are caught: the traceback goes to ``error.txt`` in the run folder and the outcome is
    ``"failed"`` (``KeyboardInterrupt`` is not caught: it stops the suite). The run's lock is held
    meanwhile: a run another process is training is left to it (``"busy"``).

    :param job: the run.
    :return: its outcome.
    """
    from sb3_qmix.experiments.run_lock import RunBusyError, RunLock

    run_dir = Path(job.run_dir)
    try:
        with RunLock(run_dir):
            result = _train(job)
    except RunBusyError as exc:
        return RunOutcome(job.experiment, job.seed, "busy", error=str(exc))
    except Exception as exc:  # noqa: BLE001 (one failed run must not stop the others)
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / "error.txt").write_text(traceback.format_exc())
        return RunOutcome(job.experiment, job.seed, "failed", error=f"{type(exc).__name__}: {exc}")
    return RunOutcome(job.experiment, job.seed, "done", result=result)


def _train(job: RunJob) -> dict[str, Any]:
    import torch as th
    from stable_baselines3.common.callbacks import BaseCallback, CallbackList

    from sb3_qmix.experiments.build import make_eval_env, make_expert_callback, make_model
    from sb3_qmix.experiments.checkpoints import RunCheckpointCallback, all_checkpoints
    from sb3_qmix.experiments.evaluation import EvalCurveCallback
    from sb3_qmix.experiments.refill import RefillBufferCallback

    th.set_num_threads(job.threads)
    config = job.config
    run_dir = Path(job.run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "error.txt").unlink(missing_ok=True)
    checkpoint_dir = run_dir / "checkpoints"
    checkpoints = all_checkpoints(checkpoint_dir)
    _check_same_config(config, run_dir, resuming=bool(checkpoints))
    save_config(config, run_dir / "config.yaml")

    record_path = config.expert.callback_kwargs.get("record_path") if config.expert is not None else None
    if record_path is not None and not os.path.isabs(record_path):
        assert config.expert is not None
        config.expert.callback_kwargs["record_path"] = str(run_dir / record_path)  # one file per run, in its folder

    tensorboard_log = str(run_dir) if tensorboard_available() else None
    expert = make_expert_callback(config, verbose=job.verbose)
    refill: RefillBufferCallback | None = None
    loaded = _load_checkpoint(job, checkpoints, tensorboard_log) if checkpoints else None
    if loaded is None:
        # From scratch: whatever an earlier attempt left (curve rows, TensorBoard run) goes.
        (run_dir / "eval.csv").unlink(missing_ok=True)
        for old in run_dir.glob("QMIX_*"):
            shutil.rmtree(old, ignore_errors=True)
        model, checkpoint, state = make_model(config, tensorboard_log=tensorboard_log), None, {}
    else:
        model, checkpoint = loaded
        state = checkpoint.state
        if expert is not None:
            expert.load_state_dict(state.get("expert", {}))
        print(f"{job.experiment} seed {job.seed}: resuming from step {checkpoint.num_timesteps}", flush=True)
        if checkpoint.buffer_path is None:
            refill = RefillBufferCallback(model.learning_starts, verbose=job.verbose)
            print(
                f"{job.experiment} seed {job.seed}: the checkpoint has no replay buffer (checkpoint.replay_buffer: "
                f"false): collecting {refill.min_transitions} transitions with the loaded policy before training goes on",
                flush=True,
            )
    resumed_from = [*state.get("resumed_from", []), *([checkpoint.num_timesteps] if checkpoint else [])]

    evaluator = EvalCurveCallback(
        make_eval_env(config),
        config.eval.freq,
        config.eval.episodes,
        csv_path=run_dir / "eval.csv",
        eval_seed=config.eval.seed,
        expert_callback=expert,
        deterministic=config.eval.deterministic,
        wall_time_offset=float(state.get("wall_time", 0.0)),
        train_time_offset=float(state.get("train_time", 0.0)),
        verbose=job.verbose,
    )

    def run_state() -> dict[str, Any]:
        return {
            "wall_time": evaluator.wall_time,
            "train_time": evaluator.train_time,
            "expert": expert.state_dict() if expert is not None else {},
            "resumed_from": resumed_from,
        }

    checkpointer = RunCheckpointCallback(
        checkpoint_dir, config.checkpoint.freq, config.checkpoint.replay_buffer, state_fn=run_state, verbose=job.verbose
    )
    callbacks: list[BaseCallback] = [cb for cb in (refill, expert, evaluator, checkpointer) if cb is not None]
    # 0 steps left (a checkpoint at the very end): learn(0) still adds the curve's final point if missing.
    remaining = max(config.total_timesteps - model.num_timesteps, 0)
    model.learn(remaining, callback=CallbackList(callbacks), reset_num_timesteps=checkpoint is None, tb_log_name="QMIX")
    result = _finish(job, model, evaluator, expert, run_state(), resumed_from)
    shutil.rmtree(checkpoint_dir, ignore_errors=True)
    return result


def _check_same_config(config: ExperimentConfig, run_dir: Path, resuming: bool) -> None:
    """Refuse to resume a run's checkpoint with another config than the one it was made with."""
    config_file = run_dir / "config.yaml"
    if resuming and config_file.is_file() and read_yaml(config_file) != read_yaml_roundtrip(config):
        raise ConfigError(
            f"{config_file}: the run's checkpoint was made with another config than {config.source} gives now. Fix: "
            f"restore the config, or delete {run_dir} to start this run again with the new one."
        )


def _load_checkpoint(job: RunJob, checkpoints: list[Any], tensorboard_log: str | None) -> tuple[Any, Any] | None:
    """Load the newest readable checkpoint; an unreadable one is set aside and the previous one tried.

    :param job: the run.
    :param checkpoints: its checkpoints, newest first (:func:`~sb3_qmix.experiments.checkpoints.all_checkpoints`).
    :param tensorboard_log: the model's TensorBoard folder.
    :return: ``(model, checkpoint)``; ``None`` when there is no checkpoint.
    :raises RuntimeError: when none of them can be read, naming the folders to delete.
    """
    from sb3_qmix.experiments.build import make_train_env
    from sb3_qmix.qmix import QMIX

    broken: list[str] = []
    for checkpoint in checkpoints:
        env = make_train_env(job.config, seed=job.config.seed + checkpoint.num_timesteps)
        try:
            model = QMIX.load(checkpoint.model_path, env=env, tensorboard_log=tensorboard_log)
            if checkpoint.buffer_path is not None:
                model.load_replay_buffer(checkpoint.buffer_path)
        except Exception as exc:  # noqa: BLE001 (a zip, pickle or torch error: any unreadable file)
            env.close()
            broken.append(f"{checkpoint.path} ({type(exc).__name__}: {exc})")
            continue
        model.num_timesteps = checkpoint.num_timesteps  # the step after the boundary was not stored: take it again
        if checkpoint.buffer_path is not None:
            model.replay_buffer.discard_pending()  # set by the expert for a step that was never stored
            model.replay_buffer.end_open_episodes()  # the envs restart: no episode goes on across the resume
        for newer in checkpoints[: len(broken)]:  # set aside, not deleted: the files can still be looked at
            newer.path.rename(newer.path.with_name("broken_" + newer.path.name))
            print(f"{job.experiment} seed {job.seed}: unreadable checkpoint {newer.path} set aside", flush=True)
        return model, checkpoint
    folders = " ".join(str(c.path) for c in checkpoints)
    raise RuntimeError(
        f"no checkpoint of this run can be read: {'; '.join(broken)}. Fix: delete {folders} "
        "and run the same command again (the run starts from scratch)."
    )


def _finish(
    job: RunJob, model: Any, evaluator: Any, expert: Any, final_state: dict[str, Any], resumed_from: list[int]
) -> dict[str, Any]:
    """Evaluate the trained model, save it and write ``result.json`` (the done marker, last).

    :return: the contents of ``result.json``.
    """
    from sb3_qmix import __version__
    from sb3_qmix.experiments.build import make_eval_env
    from sb3_qmix.experiments.evaluation import mean_return

    config = job.config
    run_dir = Path(job.run_dir)
    final_env = make_eval_env(config)
    final_mean, final_std = mean_return(model, final_env, config.eval.final_episodes, config.eval.deterministic)
    final_env.close()
    model.save(run_dir / "model.zip")
    result = {
        "experiment": job.experiment,
        "seed": job.seed,
        "env": config.env_key(),
        "total_timesteps": config.total_timesteps,
        "num_timesteps": int(model.num_timesteps),
        "final_return": float(final_mean),
        "final_std": float(final_std),
        "final_episodes": config.eval.final_episodes,
        "last_eval_return": evaluator.rows[-1]["mean_return"] if evaluator.rows else None,
        "wall_time": final_state["wall_time"],
        "train_time": final_state["train_time"],
        "query_rate": float(expert.query_rate) if expert is not None else None,
        **{key: final_state["expert"][key] for key in _expert_counters() if key in final_state["expert"]},
        "resumed_from": resumed_from,
        "sb3_qmix": __version__,
        "finished": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
    }
    _write_json(result, run_dir / RESULT_FILE)  # the done marker: written last
    return result


def read_yaml_roundtrip(config: ExperimentConfig) -> Any:
    """:return: ``config`` as :func:`~sb3_qmix.experiments.config.read_yaml` reads it back after saving."""
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "config.yaml"
        save_config(config, path)
        return read_yaml(path)


# ---------------------------------------------------------------------------------------------
# reference returns (random and scripted policies), once per env config
# ---------------------------------------------------------------------------------------------


def ensure_references(config: ExperimentConfig, experiment_dir: Path, cache: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """Measure (or reuse) the random and scripted returns of the experiment's env into ``references.json``.

    :param config: the experiment's config.
    :param experiment_dir: ``RUNS_DIR/<experiment>``.
    :param cache: references measured so far, by env key (shared by experiments with the same env).
    :return: ``{"env": env_key, "random": R, "scripted": S or None}``.
    """
    from sb3_qmix.experiments.evaluation import reference_returns, scripted_reference

    key = config.env_key()
    cache_key = json.dumps(key, sort_keys=True)
    path = experiment_dir / REFERENCES_FILE
    if path.is_file():
        stored = json.loads(path.read_text())
        # A file written before the env had a scripted policy is measured again, once.
        stale = stored.get("scripted") is None and scripted_reference(config.env) is not None
        if stored.get("env") == key and not stale:
            cache.setdefault(cache_key, stored)
            return stored
    if cache_key not in cache:
        refs = reference_returns(config.env, config.env_kwargs, config.eval.episodes, config.eval.seed)
        cache[cache_key] = {"env": key, **refs}
    experiment_dir.mkdir(parents=True, exist_ok=True)
    _write_json(cache[cache_key], path)
    return cache[cache_key]


# ---------------------------------------------------------------------------------------------
# the suite
# ---------------------------------------------------------------------------------------------


def plan_jobs(
    suite: Suite,
    runs_dir: str | os.PathLike[str],
    experiments: Iterable[str] | None = None,
    total_timesteps: int | None = None,
    threads: int = 1,
    verbose: int = 0,
) -> list[RunJob]:
    """Every (experiment, seed) run of a suite, in order.

    :param suite: the suite.
    :param runs_dir: the runs folder.
    :param experiments: only these experiments (default: all).
    :param total_timesteps: a budget that replaces every config's ``total_timesteps``.
    :param threads: torch threads per worker.
    :param verbose: verbosity of each run.
    :return: the jobs.
    :raises ConfigError: for an experiment name the suite does not have.
    """
    import copy

    names = list(suite.experiments)
    if experiments is not None:
        experiments = list(experiments)
        unknown = [n for n in experiments if n not in suite.experiments]
        if unknown:
            raise ConfigError(f"{suite.source}: no experiment named {', '.join(unknown)}. Experiments: {', '.join(names)}.")
        names = [n for n in names if n in experiments]
    jobs = []
    for name in names:
        for seed in suite.seeds:
            config = copy.deepcopy(suite.experiments[name])
            config.seed = seed
            if total_timesteps is not None:
                config.total_timesteps = int(total_timesteps)
            jobs.append(RunJob(name, seed, config, str(run_dir_of(runs_dir, name, seed)), threads, verbose))
    return jobs


def run_suite(
    suite: Suite,
    runs_dir: str | os.PathLike[str],
    workers: int | None = None,
    experiments: Iterable[str] | None = None,
    total_timesteps: int | None = None,
    threads: int = 1,
    verbose: int = 0,
    launcher: str = "local",
    address: str | None = None,
) -> SuiteOutcome:
    """Run a suite: skip finished runs, resume unfinished ones, train the rest.

    With the local launcher and ``workers > 1`` runs go to that many spawned processes
    (``torch.set_num_threads(threads)`` in each); with ``workers=1`` they run one after another
    in this process. With ``launcher="ray"`` each run is a Ray task (one CPU; one GPU as well
    for a config with ``algorithm.device: cuda``) on the cluster at ``address``, ``workers`` of
    them at most at once (``None``: as many as the cluster has CPUs), see
    :mod:`~sb3_qmix.experiments.launchers`; a task whose worker dies is run again and resumes
    from its checkpoints. Either way the same seeds give the same ``result.json`` figures. The
    random and scripted reference returns of each env config are measured here meanwhile.

    :param suite: the suite (:func:`~sb3_qmix.experiments.suite.load_suite`).
    :param runs_dir: the runs folder.
    :param workers: runs at once: local worker processes (``None``: 1), or Ray tasks in flight
        (``None``: the cluster's CPUs).
    :param experiments: only these experiments (default: all).
    :param total_timesteps: a budget that replaces every config's (finished runs are not redone).
    :param threads: torch threads per worker.
    :param verbose: 1 prints each run's evaluations and checkpoints.
    :param launcher: ``"local"`` or ``"ray"``.
    :param address: the Ray cluster's address (``None``: ``RAY_ADDRESS``, else a new local cluster).
    :return: what happened to each run.
    :raises ImportError: for ``launcher="ray"`` without Ray, naming the install command.
    """
    from sb3_qmix.experiments.launchers import gpus_of, make_launcher

    if workers is not None and workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}.")
    start = time.perf_counter()
    runs_dir = Path(os.path.abspath(runs_dir))  # Ray tasks may run elsewhere: the same path on shared storage
    jobs = plan_jobs(suite, runs_dir, experiments, total_timesteps, threads, verbose)
    outcome, todo = _skip_finished(jobs)
    _check_expert_files(suite, todo)
    cache: dict[str, dict[str, Any]] = {}
    names = list(dict.fromkeys(job.experiment for job in jobs))

    def references() -> None:
        for name in names:
            ensure_references(suite.experiments[name], runs_dir / name, cache)

    # One run left needs no worker process; a Ray cluster is worth it even for one.
    workers = workers if len(todo) > 1 else 1
    runner = make_launcher(launcher, workers=workers, threads=threads, address=address)
    if not todo:
        references()  # nothing to train: no cluster to connect to
    else:
        for job, result in runner.map(train_run, todo, meanwhile=references, gpus=lambda job: gpus_of(job.config)):
            if isinstance(result, BaseException):  # the worker died and was not run again
                result = RunOutcome(job.experiment, job.seed, "failed", error=f"{type(result).__name__}: {result}")
            _report(outcome, result)
    order = {(job.experiment, job.seed): i for i, job in enumerate(jobs)}
    outcome.runs.sort(key=lambda r: order[(r.experiment, r.seed)])
    outcome.wall_time = time.perf_counter() - start
    return outcome


def _skip_finished(jobs: list[RunJob]) -> tuple[SuiteOutcome, list[RunJob]]:
    """Print each run's status; return the outcome with the finished runs as skipped, and the runs left to do."""
    outcome = SuiteOutcome()
    todo: list[RunJob] = []
    for job in jobs:
        status = run_status(job.run_dir)
        print(f"{job.experiment} seed {job.seed}: {status}", flush=True)
        if status == "done":
            result = json.loads((Path(job.run_dir) / RESULT_FILE).read_text())
            outcome.runs.append(RunOutcome(job.experiment, job.seed, "skipped", result=result))
        else:
            todo.append(job)
    return outcome, todo


def _check_expert_files(suite: Suite, todo: list[RunJob]) -> None:
    """Check the expert files of every experiment left to run, before training anything.

    :raises ConfigError: for a missing file, naming the ``--experiments`` that leave its experiment out.
    """
    from sb3_qmix.experiments.build import check_expert_files

    for name in dict.fromkeys(job.experiment for job in todo):
        try:
            check_expert_files(suite.experiments[name])  # fail before training anything
        except ConfigError as exc:
            others = [n for n in suite.experiments if n != name]
            raise ConfigError(f"{exc} Or leave {name!r} out: --experiments {' '.join(others)}") from None


def _report(outcome: SuiteOutcome, result: RunOutcome) -> None:
    """Add a run's outcome and print it (its final return and time, or why it failed)."""
    outcome.runs.append(result)
    if result.status == "done" and result.result is not None:
        r = result.result
        print(
            f"{result.experiment} seed {result.seed}: done, final return {r['final_return']:.2f} ({r['wall_time']:.0f} s)",
            flush=True,
        )
    elif result.status == "busy":
        print(f"{result.experiment} seed {result.seed}: left to the process training it: {result.error}", flush=True)
    else:
        print(f"{result.experiment} seed {result.seed}: FAILED: {result.error}", flush=True)
