"""A persistent cache of a planner's answers, so a rerun of the same seed asks the model nothing.

One JSON object per line, ``{"key": ..., "answer": [...]}``, appended as answers arrive; the
key is a SHA-256 of everything the answer depends on (base model weights, backend, dtype,
adapter, mode, prompt version, conversation template, prompt text, action mask). Every write
is one append under an exclusive lock (POSIX ``flock``), and the header is written only into
an empty file, so processes sharing one file never truncate each other's entries. A file that
cannot be read back (corrupt, truncated mid-line, not this format) is reported once with a
warning and set aside (renamed ``<name>.corrupt``): the planner carries on with an empty cache
and starts the file afresh. A cache that cannot be written is reported once and then only
read: a failing cache never stops a run.
"""

from __future__ import annotations

import hashlib
import json
import os
import warnings
from collections.abc import Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any

try:
    import fcntl
except ImportError:  # Windows: appends of one line are not interleaved, but headers may race
    fcntl = None  # type: ignore[assignment]

_FORMAT = "sb3_qmix-answer-cache-1"


def cache_key(parts: Sequence[Any]) -> str:
    """:return: the SHA-256 hex digest of ``parts`` written as JSON"""
    return hashlib.sha256(json.dumps(list(parts), sort_keys=True, default=str).encode()).hexdigest()


class AnswerCache:
    """Answers by key, kept in a JSONL file.

    :param path: the cache file (created with its folder when missing)
    :raises ValueError: when ``path`` is a folder (naming the fix)
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path).expanduser()
        if self.path.is_dir():
            raise ValueError(
                f"cache={str(path)!r} is a folder; the answer cache is one file. Fix: "
                f"cache={str(self.path / 'answers.jsonl')!r} (any file name in it)."
            )
        self._answers: dict[str, list[int]] = {}
        self._corrupt = False  # True: the file is to be set aside at the first write
        self._writable = True
        #: answers found in the cache / asked of the model, since construction
        self.hits = 0
        self.misses = 0
        self._load()

    def _load(self) -> None:
        if not self.path.exists():
            return
        try:
            raw = self.path.read_bytes()
            lines = raw.decode("utf-8").split("\n")
            if lines and lines[-1] == "":
                lines.pop()
            elif lines:  # no final newline: the last write was cut short
                raise ValueError("the last line is truncated")
            answers: dict[str, list[int]] = {}
            for number, line in enumerate(lines, 1):
                entry = json.loads(line)
                if number == 1:
                    if entry.get("format") != _FORMAT:
                        raise ValueError(f"the first line is not an answer cache header ({_FORMAT})")
                    continue
                key, answer = entry["key"], entry["answer"]
                if not (isinstance(key, str) and isinstance(answer, list) and all(isinstance(a, int) for a in answer)):
                    raise ValueError(f"line {number} is not a cached answer")
                answers[key] = answer
        except (OSError, UnicodeDecodeError, ValueError, KeyError, TypeError, AttributeError) as err:
            warnings.warn(
                f"The planner's answer cache {self.path} cannot be read ({err}); carrying on without it "
                f"(it is renamed {self.path.name}.corrupt and started afresh at the next answer).",
                RuntimeWarning,
                stacklevel=3,
            )
            self._corrupt = True
            return
        self._answers = answers

    def __len__(self) -> int:
        return len(self._answers)

    def get(self, key: str) -> list[int] | None:
        """:return: the cached answer of ``key`` (counted as a hit), or None (counted as a miss)"""
        answer = self._answers.get(key)
        if answer is None:
            self.misses += 1
        else:
            self.hits += 1
        return answer

    def put(self, entries: dict[str, list[int]]) -> None:
        """Store answers and append them to the file.

        :param entries: answer by key
        """
        if not entries:
            return
        self._answers.update(entries)
        if not self._writable:
            return
        text = "".join(json.dumps({"key": k, "answer": [int(a) for a in v]}) + "\n" for k, v in entries.items())
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            if self._corrupt and self.path.exists():
                os.replace(self.path, self.path.with_name(self.path.name + ".corrupt"))
                self._corrupt = False
            with open(self.path, "a", encoding="utf-8") as out, _locked(out):
                if os.fstat(out.fileno()).st_size == 0:  # a new file (or one another process just created empty)
                    text = json.dumps({"format": _FORMAT}) + "\n" + text
                out.write(text)
        except OSError as err:
            self._writable = False
            warnings.warn(
                f"The planner's answer cache {self.path} cannot be written ({err}); answers are kept in memory for "
                "this run only. Fix: cache= a file in a writable folder.",
                RuntimeWarning,
                stacklevel=3,
            )


@contextmanager
def _locked(handle: IO[str]) -> Any:
    """Hold an exclusive lock on an open file (where the platform has ``flock``)."""
    if fcntl is not None:
        fcntl.flock(handle.fileno(), fcntl.LOCK_EX)
    try:
        yield handle
    finally:
        if fcntl is not None:
            handle.flush()
            fcntl.flock(handle.fileno(), fcntl.LOCK_UN)
