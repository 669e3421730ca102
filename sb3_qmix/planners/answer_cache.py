"""A persistent cache of a planner's answers, so a rerun of the same seed asks the model nothing.

One JSON object per line, ``{"key": ..., "answer": [...]}``, appended as answers arrive; the
key is a SHA-256 of everything the answer depends on (model, adapter, mode, prompt version,
conversation template, prompt text, action mask). A file that cannot be read back (corrupt,
truncated mid-line, not this format) is reported once with a warning and set aside: the planner
carries on with an empty cache and starts the file afresh.
"""

from __future__ import annotations

import hashlib
import json
import os
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

_FORMAT = "sb3_qmix-answer-cache-1"


def cache_key(parts: Sequence[Any]) -> str:
    """:return: the SHA-256 hex digest of ``parts`` written as JSON"""
    return hashlib.sha256(json.dumps(list(parts), sort_keys=True, default=str).encode()).hexdigest()


class AnswerCache:
    """Answers by key, kept in a JSONL file.

    :param path: the cache file (created with its folder when missing)
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path).expanduser()
        self._answers: dict[str, list[int]] = {}
        self._fresh = False  # True: the file is to be rewritten from scratch at the first write
        #: answers found in the cache / asked of the model, since construction
        self.hits = 0
        self.misses = 0
        self._load()

    def _load(self) -> None:
        if not self.path.exists():
            self._fresh = True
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
                "(it is started afresh at the next answer).",
                RuntimeWarning,
                stacklevel=3,
            )
            self._fresh = True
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
        self.path.parent.mkdir(parents=True, exist_ok=True)
        text = "".join(json.dumps({"key": k, "answer": [int(a) for a in v]}) + "\n" for k, v in entries.items())
        if self._fresh:
            text = json.dumps({"format": _FORMAT}) + "\n" + text
            mode = "w"
            self._fresh = False
        else:
            mode = "a"
        with open(self.path, mode, encoding="utf-8") as out:
            out.write(text)
