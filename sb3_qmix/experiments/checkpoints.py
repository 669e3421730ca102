"""Checkpoints a killed run restarts from: model, replay buffer and run state, written atomically.

A checkpoint is a folder ``step_<num_timesteps>/`` holding ``model.zip``, ``replay_buffer.pkl``
(optional) and ``state.json`` (times, expert counters, ...). It is written under a temporary
name and renamed when complete, so a run killed while saving leaves the previous checkpoint
intact. The previous checkpoint is kept as well (older ones are deleted after the rename): a
checkpoint that cannot be read back (a disk error, a partial copy) is then not the end of the
run, see :func:`all_checkpoints`.

Checkpoints are taken at episode boundaries: SB3 calls callbacks after stepping the envs but
before storing the step, so the callback notes the state at a step where every env finished its
episode and saves at the next step, once that step is stored. Then every episode in the replay
buffer is complete, and the restarted run (whose envs are reset) never splices a new episode
onto an old one. The checkpoint stands for the boundary step (``num_timesteps`` in
``state.json``); the one step taken after it is not stored, and a resumed run takes it again.
Envs whose episodes never end together (different lengths, several envs) get a checkpoint
anyway after ``max_wait`` extra vector steps; it is marked ``episode_boundary: false`` and the
runner ends the open episodes of the loaded buffer.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

MODEL_FILE = "model.zip"
BUFFER_FILE = "replay_buffer.pkl"
STATE_FILE = "state.json"
KEEP = 2  # the newest checkpoint and the previous one, its fallback


@dataclass
class Checkpoint:
    """A complete checkpoint folder.

    :param path: the folder.
    :param num_timesteps: env steps trained when it was taken.
    :param state: the contents of its ``state.json``.
    """

    path: Path
    num_timesteps: int
    state: dict[str, Any]

    @property
    def model_path(self) -> Path:
        """The saved model."""
        return self.path / MODEL_FILE

    @property
    def buffer_path(self) -> Path | None:
        """The saved replay buffer (``None`` when the checkpoint has none)."""
        path = self.path / BUFFER_FILE
        return path if path.is_file() else None


def all_checkpoints(directory: str | os.PathLike[str]) -> list[Checkpoint]:
    """The complete checkpoints in ``directory``, newest first.

    A resuming run tries them in this order: when the newest cannot be loaded, the previous one
    (kept by :meth:`RunCheckpointCallback.save`) is the fallback.

    :param directory: a run's checkpoint folder.
    :return: the checkpoints (empty when there is none).
    """
    directory = Path(directory)
    if not directory.is_dir():
        return []
    found = []
    for path in directory.glob("step_*"):
        state_file = path / STATE_FILE
        if path.is_dir() and state_file.is_file() and (path / MODEL_FILE).is_file():
            try:
                state = json.loads(state_file.read_text())
                found.append(Checkpoint(path, int(state["num_timesteps"]), state))
            except (ValueError, KeyError, TypeError):
                continue  # an unreadable state.json: the checkpoint is not complete
    return sorted(found, key=lambda c: c.num_timesteps, reverse=True)


def latest_checkpoint(directory: str | os.PathLike[str]) -> Checkpoint | None:
    """The newest complete checkpoint in ``directory``.

    :param directory: a run's checkpoint folder.
    :return: the checkpoint, or ``None`` when there is none.
    """
    found = all_checkpoints(directory)
    return found[0] if found else None


class RunCheckpointCallback(BaseCallback):
    """Save the model, its replay buffer and ``state_fn()`` every ``save_freq`` env steps.

    :param directory: where the ``step_*`` folders go.
    :param save_freq: env steps between checkpoints (0: never).
    :param save_replay_buffer: also pickle the replay buffer (needed to resume training as it was).
    :param state_fn: extra JSON-serialisable state to store (times, expert counters, ...).
    :param max_wait: vector steps to wait for an episode boundary before saving anyway.
    :param verbose: 1 prints each checkpoint.
    """

    def __init__(
        self,
        directory: str | os.PathLike[str],
        save_freq: int,
        save_replay_buffer: bool = True,
        state_fn: Callable[[], dict[str, Any]] | None = None,
        max_wait: int = 1_000,
        verbose: int = 0,
    ) -> None:
        super().__init__(verbose)
        self.directory = Path(directory)
        self.save_freq = int(save_freq)
        self.save_replay_buffer = save_replay_buffer
        self.state_fn = state_fn
        self.max_wait = int(max_wait)
        self.n_saved = 0
        self._next = 0
        self._boundary: tuple[int, dict[str, Any]] | None = None  # (steps, state) when the last step ended every episode
        self._waited = 0

    def _on_training_start(self) -> None:
        self._next = (self.num_timesteps // self.save_freq + 1) * self.save_freq if self.save_freq > 0 else 0
        self._boundary = None
        self._waited = 0

    def _on_step(self) -> bool:
        if self.save_freq > 0 and self.num_timesteps >= self._next:
            if self._boundary is not None:
                self.save(*self._boundary, episode_boundary=True)
            elif self._waited >= self.max_wait:
                stored = self.num_timesteps - self.training_env.num_envs  # this step is not stored yet
                self.save(stored, self._state(), episode_boundary=False)
            else:
                self._waited += 1
        dones = self.locals.get("dones")
        at_boundary = dones is not None and bool(np.asarray(dones, dtype=bool).all())
        # This step is stored after the callbacks run: the state at this boundary is saved at the next step.
        self._boundary = (int(self.num_timesteps), self._state()) if at_boundary else None
        return True

    def _state(self) -> dict[str, Any]:
        return dict(self.state_fn()) if self.state_fn is not None else {}

    def save(self, num_timesteps: int, state: dict[str, Any] | None = None, episode_boundary: bool = True) -> Checkpoint:
        """Write a checkpoint now (atomically), then delete all but it and the previous one.

        :param num_timesteps: the step it stands for: the last stored one (the model's count can be
            ``n_envs`` more, for the step taken after an episode boundary, which is not stored).
        :param state: extra state for ``state.json``.
        :param episode_boundary: whether every stored episode is complete (see the module docstring).
        :return: the checkpoint.
        """
        self.directory.mkdir(parents=True, exist_ok=True)
        steps = int(num_timesteps)
        final = self.directory / f"step_{steps:012d}"
        tmp = self.directory / f".tmp_step_{steps:012d}"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir()
        model: Any = self.model  # an off-policy model (QMIX)
        model.save(tmp / MODEL_FILE)
        if self.save_replay_buffer and getattr(model, "replay_buffer", None) is not None:
            model.save_replay_buffer(tmp / BUFFER_FILE)
        full_state = {**(state or {}), "num_timesteps": steps, "episode_boundary": bool(episode_boundary)}
        (tmp / STATE_FILE).write_text(json.dumps(full_state, indent=2))
        shutil.rmtree(final, ignore_errors=True)
        os.replace(tmp, final)
        for old in all_checkpoints(self.directory)[KEEP:]:
            shutil.rmtree(old.path, ignore_errors=True)
        self._next = (steps // self.save_freq + 1) * self.save_freq if self.save_freq > 0 else 0
        self._waited = 0
        self.n_saved += 1
        if self.verbose >= 1:
            print(f"checkpoint at {steps} steps: {final}", flush=True)
        return Checkpoint(final, steps, full_state)
