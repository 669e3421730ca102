"""Where runs execute: in this process, in local worker processes, or as tasks on a Ray cluster.

A launcher maps a picklable function over jobs and yields ``(job, result)`` pairs as runs
finish; a run that could not be carried out (its worker process died, the cluster lost it)
yields ``(job, exception)``. Jobs are taken from the iterable only when a slot is free, so a
caller can decide the next job from the results so far (``sb3-qmix tune`` asks Optuna for a
trial that way). ``KeyboardInterrupt`` stops the launcher: local workers are shut down and Ray
tasks still running are cancelled.

``LocalLauncher`` is the default of ``sb3-qmix benchmark`` (``--workers`` processes).
``RayLauncher`` (``--launcher ray [--address ADDR]``) runs each job as a Ray task with one CPU,
or one GPU as well when the job asks for one (a config with ``algorithm.device: cuda``). A
task whose worker dies is run again by Ray (``max_retries``); a run started again that way
resumes from its checkpoints, so on a cluster the runs folder must be storage that every node
sees at the same path.
"""

from __future__ import annotations

import concurrent.futures
import multiprocessing
import os
from collections.abc import Callable, Iterable, Iterator
from typing import Any

#: the launchers ``--launcher`` accepts
LAUNCHERS = ("local", "ray")
RAY_INSTALL = "pip install 'sb3_qmix[ray]'"


def init_worker(threads: int) -> None:
    """Limit torch (and the BLAS libraries under it) to ``threads`` threads in this process.

    :param threads: threads.
    """
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[var] = str(threads)
    import torch

    torch.set_num_threads(threads)


def import_ray() -> Any:
    """:return: the ``ray`` module.  :raises ImportError: naming the install command when it is missing."""
    try:
        import ray
    except ImportError:
        raise ImportError(f"--launcher ray needs Ray, which is not installed. Fix: {RAY_INSTALL}") from None
    return ray


class LocalLauncher:
    """Run jobs in this process (``workers=1``) or in ``workers`` spawned processes.

    :param workers: processes running jobs at once (1: one after another, in this process).
    :param threads: torch threads in each process.
    """

    def __init__(self, workers: int = 1, threads: int = 1) -> None:
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}.")
        self.workers = int(workers)
        self.threads = int(threads)

    def map(
        self,
        fn: Callable[[Any], Any],
        jobs: Iterable[Any],
        meanwhile: Callable[[], None] | None = None,
        gpus: Callable[[Any], float] | None = None,
    ) -> Iterator[tuple[Any, Any]]:
        """Run ``fn(job)`` for each job.

        :param fn: a module-level function (it is pickled into the worker processes).
        :param jobs: the jobs, taken one at a time as slots free up.
        :param meanwhile: called once in this process while the first jobs run (before them with one worker).
        :param gpus: ignored (local processes share the machine's devices).
        :return: ``(job, result)`` pairs in completion order; a job whose process died gives ``(job, exception)``.
        """
        if self.workers == 1:
            init_worker(self.threads)
            if meanwhile is not None:
                meanwhile()
            for job in jobs:
                yield job, fn(job)
            return
        context = multiprocessing.get_context("spawn")
        pool = concurrent.futures.ProcessPoolExecutor(
            self.workers, mp_context=context, initializer=init_worker, initargs=(self.threads,)
        )
        try:
            yield from _drain(pool.submit, fn, iter(jobs), self.workers, meanwhile, concurrent.futures.Future.result)
        finally:
            pool.shutdown(wait=True, cancel_futures=True)


def _drain(
    submit: Callable[..., Any],
    fn: Callable[[Any], Any],
    jobs: Iterator[Any],
    slots: int,
    meanwhile: Callable[[], None] | None,
    result: Callable[[Any], Any],
) -> Iterator[tuple[Any, Any]]:
    """Keep ``slots`` process-pool futures in flight; yield each as it completes."""
    pending: dict[Any, Any] = {}

    def refill() -> None:
        while len(pending) < slots:
            job = next(jobs, _END)
            if job is _END:
                return
            pending[submit(fn, job)] = job

    refill()
    if meanwhile is not None:
        meanwhile()
    while pending:
        done, _ = concurrent.futures.wait(pending, return_when=concurrent.futures.FIRST_COMPLETED)
        for future in done:
            job = pending.pop(future)
            try:
                value = result(future)
            except Exception as exc:  # noqa: BLE001 (a worker killed from outside: BrokenProcessPool)
                value = exc
            yield job, value
        refill()


_END = object()


def _ray_call(fn: Callable[[Any], Any], job: Any, threads: int, cwd: str) -> Any:
    """The body of a Ray task: the driver's thread count and (where it exists) working directory, then ``fn(job)``."""
    init_worker(threads)
    if os.path.isdir(cwd):
        os.chdir(cwd)  # relative paths in configs (an LLM adapter folder) mean what they mean to the driver
    return fn(job)


class RayLauncher:
    """Run each job as a Ray task: one CPU, plus one GPU where ``gpus(job)`` asks for it.

    Connects to the cluster at ``address`` (``"auto"``: the one ``ray start`` runs on this
    machine; ``None``: the ``RAY_ADDRESS`` variable, else a new local cluster), unless Ray is
    initialised already. A task whose worker process dies is run again, up to ``max_retries``
    times; exceptions that ``fn`` raises are not retried.

    :param address: the cluster's address.
    :param threads: torch threads in each task.
    :param max_retries: reruns of a task whose worker died.
    :param slots: tasks in flight at once (``None``: the cluster's CPUs).
    """

    def __init__(self, address: str | None = None, threads: int = 1, max_retries: int = 3, slots: int | None = None) -> None:
        self.ray = import_ray()
        self.address = address
        self.threads = int(threads)
        self.max_retries = int(max_retries)
        self.slots = slots

    def _connect(self) -> None:
        ray = self.ray
        if ray.is_initialized():
            return
        if self.address is None and not os.environ.get("RAY_ADDRESS"):
            ray.init(include_dashboard=False)  # a new cluster on this machine
        else:
            ray.init(address=self.address)

    def map(
        self,
        fn: Callable[[Any], Any],
        jobs: Iterable[Any],
        meanwhile: Callable[[], None] | None = None,
        gpus: Callable[[Any], float] | None = None,
    ) -> Iterator[tuple[Any, Any]]:
        """Run ``fn(job)`` for each job as a Ray task.

        :param fn: a module-level function (workers import it: sb3_qmix must be installed on every node).
        :param jobs: the jobs, taken one at a time as slots free up.
        :param meanwhile: called once in this process while the first tasks run.
        :param gpus: GPUs a job's task asks for (default: none).
        :return: ``(job, result)`` pairs in completion order; a task Ray gave up on gives ``(job, exception)``.
        """
        ray = self.ray
        self._connect()
        slots = self.slots or max(int(ray.cluster_resources().get("CPU", 1)), 1)
        task = ray.remote(_ray_call)
        cwd = os.getcwd()
        jobs = iter(jobs)
        pending: dict[Any, Any] = {}

        def refill() -> None:
            while len(pending) < slots:
                job = next(jobs, _END)
                if job is _END:
                    return
                options = {"num_cpus": 1, "num_gpus": float(gpus(job)) if gpus is not None else 0.0}
                ref = task.options(max_retries=self.max_retries, **options).remote(fn, job, self.threads, cwd)
                pending[ref] = job

        try:
            refill()
            if meanwhile is not None:
                meanwhile()
            while pending:
                done, _ = ray.wait(list(pending), num_returns=1)
                job = pending.pop(done[0])
                try:
                    value = ray.get(done[0])
                except ray.exceptions.RayError as exc:  # the task's worker died more than max_retries times
                    value = exc
                yield job, value
                refill()
        finally:
            for ref in pending:  # interrupted: nothing keeps running on the cluster
                ray.cancel(ref, force=True)


def make_launcher(name: str, workers: int = 1, threads: int = 1, address: str | None = None) -> LocalLauncher | RayLauncher:
    """Build a launcher by name.

    :param name: ``"local"`` or ``"ray"``.
    :param workers: processes of the local launcher.
    :param threads: torch threads per run.
    :param address: the Ray cluster's address (``ray`` only).
    :return: the launcher.
    :raises ValueError: for another name, or an address given to the local launcher.
    :raises ImportError: for ``ray`` without Ray installed, with the install command.
    """
    if name == "local":
        if address is not None:
            raise ValueError("--address is the Ray cluster's address. Fix: add --launcher ray, or drop --address.")
        return LocalLauncher(workers, threads)
    if name == "ray":
        return RayLauncher(address, threads)
    raise ValueError(f"unknown launcher {name!r}: one of {', '.join(LAUNCHERS)}.")


def gpus_of(config: Any) -> float:
    """:return: 1 when an experiment config asks for a GPU (``algorithm.device`` ``cuda`` or ``cuda:N``), else 0."""
    device = str(config.algorithm.get("device", "auto"))
    return 1.0 if device.startswith("cuda") else 0.0
