"""Hyper-parameter search with Optuna, as rl-baselines3-zoo does it: ``sb3-qmix tune CONFIG.yaml --trials N``.

The config's ``tune`` block (:mod:`~sb3_qmix.experiments.search_space`) declares the search
space. Each trial samples it, trains the config with those values for its ``total_timesteps``,
and reports each point of the evaluation curve (``eval.freq``, ``eval.episodes``) to Optuna;
the median pruner stops a trial whose curve falls below the median of the earlier trials at
the same step. A trial's value is the mean return of its final evaluation
(``eval.final_episodes`` episodes, as in ``result.json``); the study maximises it.

Layout of a study folder::

    OUT_DIR/study.db              the Optuna storage (default; study.log with --launcher ray; --storage names another)
    OUT_DIR/trial_<n>/config.yaml the trial's config (sampled values in place)
                      eval.csv    its evaluation curve
                      error.txt   the traceback of a trial that failed
    OUT_DIR/best.yaml             the best trial's config, without the tune block: sb3-qmix train takes it

Resuming: the study lives in its storage, and ``--trials N`` counts the finished trials of the
study (complete or pruned), so running the same command again goes on to N. A trial that was
running when the study was stopped (Ctrl-C, a killed process) is marked failed and its values
are queued again, so the next trial redoes it from the start. One ``tune`` process drives a
study at a time; with ``--launcher ray`` its trials run as Ray tasks, reporting to the storage,
which must then be one every node reaches: a database URL, or a journal file on shared storage
(a storage ending in ``.log`` is Optuna's ``JournalStorage``, as in rl-baselines3-zoo; it is the
default with Ray). A sqlite file is safe on one machine only: its locking is broken on many NFS
mounts.
"""

from __future__ import annotations

import json
import os
import traceback
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sb3_qmix.experiments.config import ConfigError, config_from_dict, save_config
from sb3_qmix.experiments.evaluation import EvalCurveCallback
from sb3_qmix.experiments.search_space import TuneSettings, apply_params
from sb3_qmix.experiments.settings import ExperimentConfig
from sb3_qmix.experiments.yaml_io import write_yaml

OPTUNA_INSTALL = "pip install 'sb3_qmix[optuna]'"
BEST_FILE = "best.yaml"
#: trials failing in a row before ``tune`` gives up (a broken config fails every trial)
MAX_FAILURES = 3


def import_optuna() -> Any:
    """:return: the ``optuna`` module.  :raises ImportError: naming the install command when it is missing."""
    try:
        import optuna
    except ImportError:
        raise ImportError(f"sb3-qmix tune needs Optuna, which is not installed. Fix: {OPTUNA_INSTALL}") from None
    return optuna


def make_sampler(settings: TuneSettings, n_existing: int = 0) -> Any:
    """The Optuna sampler of a ``tune`` block: TPE after ``n_startup_trials`` random trials, or random.

    :param settings: the ``tune`` block.
    :param n_existing: trials the study has already; added to the seed, so a resumed study does not
        draw its first trials' values again.
    :return: the sampler.
    """
    optuna = import_optuna()
    seed = None if settings.seed is None else settings.seed + n_existing
    if settings.sampler == "random":
        return optuna.samplers.RandomSampler(seed=seed)
    return optuna.samplers.TPESampler(n_startup_trials=settings.n_startup_trials, seed=seed)


def make_pruner(settings: TuneSettings, total_timesteps: int) -> Any:
    """:return: the Optuna pruner: the median of earlier trials' curves, after warm-up (or none).

    :param settings: the ``tune`` block.
    :param total_timesteps: the trials' budget (the default warm-up is a third of it).
    """
    optuna = import_optuna()
    if settings.pruner == "none":
        return optuna.pruners.NopPruner()
    warmup = settings.n_warmup_steps if settings.n_warmup_steps is not None else total_timesteps // 3
    return optuna.pruners.MedianPruner(n_startup_trials=settings.n_startup_trials, n_warmup_steps=warmup)


class TrialEvalCallback(EvalCurveCallback):
    """The evaluation curve of a trial: each point is reported to the trial, and training stops when it is pruned.

    :param trial: the ``optuna.Trial``.
    :param args: :class:`~sb3_qmix.experiments.evaluation.EvalCurveCallback`'s arguments.
    :param kwargs: its keyword arguments.
    """

    def __init__(self, trial: Any, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.trial = trial
        self.pruned = False

    def _evaluate(self) -> None:
        super()._evaluate()
        row = self.rows[-1]
        self.trial.report(row["mean_return"], int(row["timesteps"]))
        if self.trial.should_prune():
            self.pruned = True

    def _on_step(self) -> bool:
        super()._on_step()
        return not self.pruned  # False stops SB3's learn()

    def _on_training_end(self) -> None:
        if not self.pruned:  # a pruned trial needs no final point
            super()._on_training_end()


@dataclass
class TrialJob:
    """One trial: where its study is, its sampled config and its folder.

    :param storage: the study's storage URL.
    :param study_name: the study.
    :param trial_id: the trial's storage id (``trial._trial_id``).
    :param number: the trial's number in the study.
    :param params: the sampled values, by dotted key.
    :param config: the config with them in place (no ``tune`` block).
    :param settings: the ``tune`` block (its pruner decides).
    :param trial_dir: the trial's folder.
    :param verbose: 1 prints each evaluation.
    """

    storage: str
    study_name: str
    trial_id: int
    number: int
    params: dict[str, Any]
    config: ExperimentConfig
    settings: TuneSettings
    trial_dir: str
    verbose: int = 0


@dataclass
class TrialOutcome:
    """:param number: the trial.  :param state: ``complete``, ``pruned`` or ``failed``.  :param value: its value.
    :param step: env steps trained.  :param error: the error of a failed trial."""

    number: int
    state: str
    value: float | None = None
    step: int = 0
    error: str | None = None


def run_trial(job: TrialJob) -> TrialOutcome:
    """Train one trial, reporting its evaluation curve to the study's storage (in this process or a Ray task).

    :param job: the trial.
    :return: its outcome (errors are caught: the traceback goes to ``error.txt``).
    """
    trial_dir = Path(job.trial_dir)
    trial_dir.mkdir(parents=True, exist_ok=True)
    try:
        return _train_trial(job)
    except Exception as exc:  # noqa: BLE001 (a failed trial must not stop the study)
        (trial_dir / "error.txt").write_text(traceback.format_exc())
        return TrialOutcome(job.number, "failed", error=f"{type(exc).__name__}: {exc}")


def _train_trial(job: TrialJob) -> TrialOutcome:
    from stable_baselines3.common.callbacks import BaseCallback, CallbackList

    from sb3_qmix.experiments.build import make_eval_env, make_expert_callback, make_model
    from sb3_qmix.experiments.evaluation import mean_return

    optuna = import_optuna()
    config = job.config
    trial_dir = Path(job.trial_dir)
    study = optuna.load_study(
        study_name=job.study_name, storage=open_storage(job.storage), pruner=make_pruner(job.settings, config.total_timesteps)
    )
    trial = optuna.trial.Trial(study, job.trial_id)
    save_config(config, trial_dir / "config.yaml")
    (trial_dir / "eval.csv").unlink(missing_ok=True)
    expert = make_expert_callback(config, verbose=job.verbose)
    model = make_model(config)
    evaluator = TrialEvalCallback(
        trial, make_eval_env(config), config.eval.freq, config.eval.episodes, csv_path=trial_dir / "eval.csv",
        eval_seed=config.eval.seed, expert_callback=expert, deterministic=config.eval.deterministic, verbose=job.verbose,
    )  # fmt: skip
    callbacks: list[BaseCallback] = [cb for cb in (expert, evaluator) if cb is not None]
    model.learn(config.total_timesteps, callback=CallbackList(callbacks))
    if evaluator.pruned:
        last = evaluator.rows[-1]
        return TrialOutcome(job.number, "pruned", value=last["mean_return"], step=int(model.num_timesteps))
    env = make_eval_env(config)
    value, _ = mean_return(model, env, config.eval.final_episodes, config.eval.deterministic)
    env.close()
    return TrialOutcome(job.number, "complete", value=float(value), step=int(model.num_timesteps))


@dataclass
class TuneOutcome:
    """What a ``tune`` call did.

    :param trials: the outcomes of the trials run in this call.
    :param n_finished: finished trials (complete or pruned) of the study now.
    :param best_value: the best trial's value (``None`` when no trial completed).
    :param best_params: its sampled values.
    :param best_config: the file its config was written to.
    :param requeued: numbers of interrupted trials whose values were queued again.
    """

    trials: list[TrialOutcome] = field(default_factory=list)
    n_finished: int = 0
    best_value: float | None = None
    best_params: dict[str, Any] = field(default_factory=dict)
    best_config: str | None = None
    requeued: list[int] = field(default_factory=list)


JOURNAL_SUFFIX = ".log"


def default_storage(out_dir: str | os.PathLike[str], launcher: str = "local") -> str:
    """The study's storage when ``--storage`` is not given (absolute paths: Ray tasks open them from anywhere).

    :param out_dir: the study folder.
    :param launcher: ``"local"``: ``sqlite:///OUT_DIR/study.db``; ``"ray"``: the journal file
        ``OUT_DIR/study.log``, which trials on other machines can share over NFS.
    :return: the storage.
    """
    if launcher == "ray":
        return os.path.abspath(os.path.join(out_dir, "study" + JOURNAL_SUFFIX))
    return f"sqlite:///{os.path.abspath(os.path.join(out_dir, 'study.db'))}"


def open_storage(storage: str) -> Any:
    """What Optuna's ``storage=`` gets: a journal file for a path ending in ``.log``, else the URL itself.

    :param storage: a storage URL (``sqlite:///...``, ``postgresql://...``) or a journal file path.
    :return: the URL, or an ``optuna.storages.JournalStorage`` on that file.
    """
    if not storage.endswith(JOURNAL_SUFFIX):
        return storage
    from optuna.storages import JournalStorage
    from optuna.storages.journal import JournalFileBackend

    Path(storage).parent.mkdir(parents=True, exist_ok=True)
    return JournalStorage(JournalFileBackend(storage))


def _config_key(config: ExperimentConfig) -> str:
    data = config.to_dict()
    data.pop("name", None)
    return json.dumps(data, sort_keys=True)


def tune(
    config: ExperimentConfig,
    n_trials: int,
    out_dir: str | os.PathLike[str],
    storage: str | None = None,
    study_name: str | None = None,
    launcher: str = "local",
    address: str | None = None,
    threads: int = 1,
    verbose: int = 0,
) -> TuneOutcome:
    """Run (or resume) a study until it has ``n_trials`` finished trials, then write the best config.

    :param config: a config with a ``tune`` block.
    :param n_trials: finished trials (complete or pruned) the study should have.
    :param out_dir: the study folder (trial folders, ``best.yaml``, the default storage).
    :param storage: an Optuna storage URL, or a journal file ending in ``.log`` (default: :func:`default_storage`).
    :param study_name: the study's name in the storage (default: the config's name).
    :param launcher: ``"local"`` (trials one after another in this process) or ``"ray"`` (Ray tasks, as many
        at once as the cluster has CPUs).
    :param address: the Ray cluster's address.
    :param threads: torch threads per trial.
    :param verbose: 1 prints each trial's evaluations.
    :return: what happened.
    :raises ConfigError: when the config has no ``tune`` block, or the study in the storage was made with
        another config.
    :raises ImportError: without Optuna (or Ray, for ``launcher="ray"``), naming the install command.
    """
    from sb3_qmix.experiments.launchers import gpus_of, make_launcher

    optuna = import_optuna()  # before anything is written: without Optuna, nothing is
    settings = config.tune
    if settings is None:
        raise ConfigError(
            f"{config.source or config.name}: no 'tune' block: sb3-qmix tune needs the search space. Fix: add e.g.\n"
            "tune:\n  search_space:\n    algorithm.learning_rate: {low: 1e-4, high: 1e-2, log: true}"
        )
    if n_trials < 1:
        raise ValueError(f"--trials must be >= 1, got {n_trials}.")
    out = Path(os.path.abspath(out_dir))
    out.mkdir(parents=True, exist_ok=True)
    storage = storage or default_storage(out, launcher)
    study_name = study_name or config.name
    runner = make_launcher(launcher, workers=1, threads=threads, address=address)
    study = _open_study(config, settings, storage, study_name)
    result = TuneOutcome()
    result.requeued = _requeue_interrupted(study)
    drive = _StudyDriver(study, config, settings, storage, study_name, out, n_trials, verbose)
    for job, outcome in runner.map(run_trial, drive.jobs(), gpus=lambda job: gpus_of(job.config)):
        result.trials.append(drive.tell(job, outcome))
    result.n_finished = drive.finished()
    if any(t.state == optuna.trial.TrialState.COMPLETE for t in study.get_trials(deepcopy=False)):
        best = study.best_trial
        result.best_value, result.best_params = float(best.value), dict(best.params)
        result.best_config = str(write_best_config(config, best.params, out / BEST_FILE, best.number, best.value))
    return result


def _open_study(config: ExperimentConfig, settings: TuneSettings, storage: str, study_name: str) -> Any:
    """Create or load the study; refuse one made with another config.

    :return: the ``optuna.Study``, its sampler seeded past the trials it has.
    :raises ConfigError: when the study in the storage was made with another config.
    """
    optuna = import_optuna()
    optuna.logging.set_verbosity(optuna.logging.WARNING)  # tune's own lines say what happens
    study = optuna.create_study(
        study_name=study_name, storage=open_storage(storage), load_if_exists=True, direction="maximize",
        pruner=make_pruner(settings, config.total_timesteps),
    )  # fmt: skip
    study.sampler = make_sampler(settings, n_existing=len(study.get_trials(deepcopy=False)))
    key = study.user_attrs.get("config")
    if key is None:
        study.set_user_attr("config", _config_key(config))
    elif key != _config_key(config):
        raise ConfigError(
            f"{config.source or config.name}: study {study_name!r} in {storage} was made with another config. Fix: "
            "restore the config, pick another --study-name, or delete the study's storage to start again."
        )
    return study


def _requeue_interrupted(study: Any) -> list[int]:
    """Mark the trials left running by a stopped ``tune`` process failed and queue their values again.

    :return: their numbers.
    """
    state = import_optuna().trial.TrialState
    requeued = []
    for stale in study.get_trials(deepcopy=False, states=(state.RUNNING,)):
        study.tell(stale.number, state=state.FAIL)
        study.enqueue_trial(stale.params, user_attrs={"retry_of": stale.number})
        requeued.append(stale.number)
        print(f"trial {stale.number}: interrupted, queued again", flush=True)
    return requeued


class _StudyDriver:
    """Asks the study for trials while it needs more, and tells it how each went.

    The launcher takes the next job only when a slot is free, so :meth:`jobs` decides each
    trial from the results told so far. ``MAX_FAILURES`` failed trials in a row stop it.
    """

    def __init__(
        self,
        study: Any,
        config: ExperimentConfig,
        settings: TuneSettings,
        storage: str,
        study_name: str,
        out: Path,
        n_trials: int,
        verbose: int,
    ) -> None:
        self.study, self.config, self.settings = study, config, settings
        self.storage, self.study_name, self.out, self.n_trials, self.verbose = storage, study_name, out, n_trials, verbose
        self.state = import_optuna().trial.TrialState
        self.in_flight = 0
        self.failures = 0

    def finished(self) -> int:
        """:return: the study's finished trials (complete or pruned)."""
        return len(self.study.get_trials(deepcopy=False, states=(self.state.COMPLETE, self.state.PRUNED)))

    def jobs(self) -> Iterator[TrialJob]:
        """:return: one job per new trial, while the study has fewer than ``n_trials`` finished ones."""
        config = self.config
        while self.finished() + self.in_flight < self.n_trials and self.failures < MAX_FAILURES:
            trial = self.study.ask()
            params = self.settings.suggest(trial)
            try:  # each value was checked on load; a combination of them can still be refused
                label = f"{config.source} (trial {trial.number})"
                trial_config = config_from_dict(apply_params(config.to_dict(), params), label)
            except ConfigError as exc:
                self.study.tell(trial.number, state=self.state.FAIL)
                self.failures += 1
                print(f"trial {trial.number}: FAILED: {exc}", flush=True)
                continue
            trial_config.name = f"{config.name}_trial_{trial.number}"
            self.in_flight += 1
            print(f"trial {trial.number}: {_format_params(params)}", flush=True)
            yield TrialJob(
                self.storage, self.study_name, trial._trial_id, trial.number, params, trial_config, self.settings,
                str(self.out / f"trial_{trial.number}"), self.verbose,
            )  # fmt: skip

    def tell(self, job: TrialJob, outcome: TrialOutcome | BaseException) -> TrialOutcome:
        """Report a finished trial to the study and print it.

        :param job: the trial.
        :param outcome: its outcome, or the exception of a Ray task whose worker died for good.
        :return: the outcome.
        """
        self.in_flight -= 1
        if isinstance(outcome, BaseException):
            outcome = TrialOutcome(job.number, "failed", error=f"{type(outcome).__name__}: {outcome}")
        if outcome.state == "complete":
            self.study.tell(job.number, outcome.value)
            self.failures = 0
            print(f"trial {job.number}: return {outcome.value:.2f}", flush=True)
        elif outcome.state == "pruned":
            self.study.tell(job.number, state=self.state.PRUNED)
            self.failures = 0
            print(f"trial {job.number}: pruned at step {outcome.step} (return {outcome.value:.2f})", flush=True)
        else:
            self.study.tell(job.number, state=self.state.FAIL)
            self.failures += 1
            print(f"trial {job.number}: FAILED: {outcome.error} (see {job.trial_dir}/error.txt)", flush=True)
        return outcome


def write_best_config(
    config: ExperimentConfig, params: dict[str, Any], path: str | os.PathLike[str], number: int, value: float
) -> Path:
    """Write ``config`` with ``params`` in place and no ``tune`` block: a file ``sb3-qmix train`` takes.

    :param config: the tuned config.
    :param params: the best trial's values, by dotted key.
    :param path: the file.
    :param number: the best trial's number.
    :param value: its value.
    :return: the file.
    """
    data = apply_params(config.to_dict(), params)
    data["name"] = f"{config.name}_best"
    data["description"] = f"best of study {config.name!r} (trial {number}, return {value:.2f}): {_format_params(params)}"
    config_from_dict(data, str(path))  # what train will read: validated before it is written
    write_yaml(data, path)
    return Path(path)


def _format_params(params: dict[str, Any]) -> str:
    return ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in params.items())
