"""Where runs execute: in this process, in local worker processes, or as tasks on a Ray cluster.

A launcher maps a picklable function over jobs and yields ``(job, result)`` pairs as runs
finish; a run that could not be carried out (its worker process died, the cluster lost it)
yields ``(job, exception)``. Jobs are taken from the iterable only when a slot is free, so a
caller can decide the next job from the results so far (``sb3-qmix tune`` asks Optuna for a
trial that way). ``KeyboardInterrupt`` stops the launcher: local workers are shut down and Ray
tasks still running are cancelled.

``LocalLauncher`` is the default of ``sb3-qmix benchmark`` (``--workers`` processes).
``RayLauncher`` (``--launcher ray [--address ADDR]``) runs each job as a Ray task with one CPU,
or one GPU as well when the job asks for one (a config with ``algorithm.device: cuda``), as
many at once as the cluster has CPUs, or ``--workers`` at most. A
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

        def wait(futures: Iterable[Any]) -> Iterable[Any]:
            return concurrent.futures.wait(futures, return_when=concurrent.futures.FIRST_COMPLETED)[0]

        def result(future: Any) -> Any:
            try:
                return future.result()
            except Exception as exc:  # noqa: BLE001 (a worker killed from outside: BrokenProcessPool)
                return exc

        try:
            yield from run_in_slots(lambda job: pool.submit(fn, job), iter(jobs), self.workers, meanwhile, wait, result)
        finally:
            pool.shutdown(wait=True, cancel_futures=True)


def run_in_slots(
    submit: Callable[[Any], Any],
    jobs: Iterator[Any],
    slots: int,
    meanwhile: Callable[[], None] | None,
    wait: Callable[[Iterable[Any]], Iterable[Any]],
    result: Callable[[Any], Any],
    cancel: Callable[[Any], None] | None = None,
) -> Iterator[tuple[Any, Any]]:
    """Keep ``slots`` jobs in flight, taking the next job only when one finishes; yield each as it finishes.

    The loop both launchers share: ``submit`` starts a job and returns its handle (a future, a
    Ray ``ObjectRef``), ``wait`` returns the handles that finished among those given, ``result``
    the value of a finished one (or the exception that stands for it).

    :param submit: ``submit(job) -> handle``.
    :param jobs: the jobs, taken one at a time.
    :param slots: jobs in flight at once.
    :param meanwhile: called once, after the first jobs were submitted.
    :param wait: ``wait(handles) -> finished handles`` (at least one; blocks until then).
    :param result: ``result(handle) -> value``.
    :param cancel: called for each handle still in flight when the loop stops early (Ctrl-C, or
        the caller stopped iterating).
    :return: ``(job, value)`` pairs in completion order.
    """
    pending: dict[Any, Any] = {}

    def refill() -> None:
        while len(pending) < slots:
            job = next(jobs, _END)
            if job is _END:
                return
            pending[submit(job)] = job

    try:
        refill()
        if meanwhile is not None:
            meanwhile()
        while pending:
            for handle in wait(list(pending)):
                yield pending.pop(handle), result(handle)
            refill()
    finally:
        if cancel is not None:
            for handle in pending:  # stopped early: nothing keeps running
                cancel(handle)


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
    :param slots: tasks in flight at once (``None``: the cluster's CPUs; ``--workers`` sets it).
    :raises ValueError: for ``slots < 1``.
    :raises ImportError: without Ray, naming the install command.
    """

    def __init__(self, address: str | None = None, threads: int = 1, max_retries: int = 3, slots: int | None = None) -> None:
        if slots is not None and slots < 1:
            raise ValueError(f"--workers (tasks in flight at once) must be >= 1, got {slots}.")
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

        def submit(job: Any) -> Any:
            options = {"num_cpus": 1, "num_gpus": float(gpus(job)) if gpus is not None else 0.0}
            return task.options(max_retries=self.max_retries, **options).remote(fn, job, self.threads, cwd)

        def wait(refs: Iterable[Any]) -> Iterable[Any]:
            return ray.wait(list(refs), num_returns=1)[0]

        def result(ref: Any) -> Any:
            try:
                return ray.get(ref)
            except ray.exceptions.RayError as exc:  # the task's worker died more than max_retries times
                return exc

        yield from run_in_slots(
            submit, iter(jobs), slots, meanwhile, wait, result, cancel=lambda ref: ray.cancel(ref, force=True)
        )


def make_launcher(
    name: str, workers: int | None = None, threads: int = 1, address: str | None = None
) -> LocalLauncher | RayLauncher:
    """Build a launcher by name.

    :param name: ``"local"`` or ``"ray"``.
    :param workers: runs at once: processes of the local launcher (``None``: 1), Ray tasks in
        flight (``None``: as many as the cluster has CPUs).
    :param threads: torch threads per run.
    :param address: the Ray cluster's address (``ray`` only).
    :return: the launcher.
    :raises ValueError: for another name, or an address given to the local launcher.
    :raises ImportError: for ``ray`` without Ray installed, with the install command.
    """
    if name == "local":
        if address is not None:
            raise ValueError("--address is the Ray cluster's address. Fix: add --launcher ray, or drop --address.")
        return LocalLauncher(workers or 1, threads)
    if name == "ray":
        return RayLauncher(address, threads, slots=workers)
    raise ValueError(f"unknown launcher {name!r}: one of {', '.join(LAUNCHERS)}.")


def gpus_of(config: Any) -> float:
    """:return: 1 when an experiment config asks for a GPU (``algorithm.device`` ``cuda`` or ``cuda:N``), else 0."""
    device = str(config.algorithm.get("device", "auto"))
    return 1.0 if device.startswith("cuda") else 0.0
