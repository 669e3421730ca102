"""Recording the expert's steps: in memory, as JSONL, or through a user's function."""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from typing import Any, TextIO

import numpy as np

ObsSlice = dict[str, np.ndarray]  # one env's observation: obs (n_agents, obs_dim), state, action_mask
Recorder = Callable[[ObsSlice, np.ndarray], None]


class ExpertStepRecorder:
    """Keeps every successful expert step where asked.

    :param record: keep each step in :attr:`transitions` (dicts of ``obs``, ``state``, ``action_mask``,
        ``actions``, ``timestep``).
    :param path: append each step to this JSONL file (``obs``, ``action_mask``, ``actions`` as lists, ``timestep``).
    :param recorder: called as ``recorder(obs_env_slice, actions)`` for each step.
    """

    def __init__(
        self, record: bool = False, path: str | os.PathLike[str] | None = None, recorder: Recorder | None = None
    ) -> None:
        self.record = record
        self.path = path
        self.recorder = recorder
        self.transitions: list[dict[str, Any]] = []
        self._file: TextIO | None = None

    def open(self) -> None:
        """Open the JSONL file (append) when a path is set."""
        if self.path is not None and self._file is None:
            self._file = open(self.path, "a", encoding="utf-8")  # noqa: SIM115 (closed by close())

    def close(self) -> None:
        """Close the JSONL file."""
        if self._file is not None:
            self._file.close()
            self._file = None

    def __call__(self, obs: ObsSlice, actions: np.ndarray, timestep: int) -> None:
        """Record one step (``obs`` are views into the batch: copied where kept)."""
        if self.record:
            entry: dict[str, Any] = {key: np.array(value, copy=True) for key, value in obs.items()}
            entry.update(actions=actions.copy(), timestep=timestep)
            self.transitions.append(entry)
        if self._file is not None:
            line = {"obs": np.asarray(obs["obs"]).tolist(), "actions": actions.tolist(), "timestep": timestep}
            if "action_mask" in obs:
                line["action_mask"] = np.asarray(obs["action_mask"]).astype(int).tolist()
            self._file.write(json.dumps(line) + "\n")
        if self.recorder is not None:
            self.recorder(obs, actions)
