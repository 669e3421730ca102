"""One process per run: an advisory lock on a file in the run folder.

Two ``sb3-qmix benchmark`` processes given the same runs folder each plan an unfinished run as
theirs; without a lock both train it and overwrite each other's ``eval.csv`` and checkpoints. The
lock is ``fcntl.flock`` on ``run.lock``: the kernel drops it when its process ends, however it
ends, so a crashed or killed run never leaves a stale lock behind (a lock *file* created with
``O_EXCL`` would, and would need a heartbeat to tell). On Windows, which has no ``flock``, runs
are not locked.
"""

from __future__ import annotations

import os
import socket
from pathlib import Path
from types import TracebackType

LOCK_FILE = "run.lock"


class RunBusyError(RuntimeError):
    """The run is being trained by another process (its ``run.lock`` is held).

    :param run_dir: the run's folder.
    :param holder: who holds the lock, as it wrote itself into the file (``"pid N on HOST"``).
    """

    def __init__(self, run_dir: Path, holder: str) -> None:
        super().__init__(f"{run_dir} is being trained by {holder} (it holds {run_dir / LOCK_FILE})")
        self.holder = holder


class RunLock:
    """Hold ``run_dir/run.lock`` for as long as the ``with`` block runs.

    :param run_dir: the run's folder (created if missing).
    :raises RunBusyError: on entry, when another process holds the lock; the message names it.
    """

    def __init__(self, run_dir: str | os.PathLike[str]) -> None:
        self.run_dir = Path(run_dir)
        self._fd: int | None = None

    def __enter__(self) -> RunLock:
        try:
            import fcntl
        except ImportError:  # Windows: no flock
            return self
        self.run_dir.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.run_dir / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _holder_of(fd)
            os.close(fd)
            raise RunBusyError(self.run_dir, holder) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"pid {os.getpid()} on {socket.gethostname()}".encode(), 0)
        self._fd = fd
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        if self._fd is not None:
            os.close(self._fd)  # closing the descriptor releases the lock; the file stays (harmless)
            self._fd = None


def run_holder(run_dir: str | os.PathLike[str]) -> str | None:
    """:return: who holds the run's lock (``"pid N on HOST"``), or ``None`` when no process does."""
    path = Path(run_dir) / LOCK_FILE
    try:
        import fcntl
    except ImportError:  # Windows: runs are not locked
        return None
    if not path.is_file():
        return None
    fd = os.open(path, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)  # a probe: it fails only under a holder's exclusive lock
    except BlockingIOError:
        return _holder_of(fd)
    finally:
        os.close(fd)  # (also drops the probe's shared lock)
    return None


def _holder_of(fd: int) -> str:
    """:return: what the lock's holder wrote into the file (``"pid N on HOST"``)."""
    return os.pread(fd, 200, 0).decode(errors="replace").strip() or "another process"
