"""Refill an empty replay buffer before a resumed run trains again.

A checkpoint taken with ``checkpoint.replay_buffer: false`` restores the model and
``num_timesteps`` but not the transitions. ``num_timesteps`` is then past ``learning_starts``,
so SB3 would call ``train()`` at the first rollout's end and sample an empty buffer.
:class:`RefillBufferCallback` holds the gradient steps back until the buffer holds as many
finished transitions as a fresh run collects before learning (``learning_starts``, at least one
finished episode). The refill acts with the loaded policy and its current exploration rate (and
the expert, when there is one), and its steps count in the run's budget.
"""

from __future__ import annotations

from typing import Any

from stable_baselines3.common.callbacks import BaseCallback


class RefillBufferCallback(BaseCallback):
    """Skip training until the replay buffer holds ``min_transitions`` finished transitions.

    The model's ``gradient_steps`` is set to 0 only between the end of a rollout and the start of
    the next one (where SB3 reads it to decide whether to train), so a model saved by another
    callback during a rollout keeps its own value.

    :param min_transitions: finished transitions to collect first (at least one finished episode
        is always needed).
    :param verbose: 1 prints when training goes on again.
    """

    def __init__(self, min_transitions: int, verbose: int = 0) -> None:
        super().__init__(verbose)
        self.min_transitions = max(int(min_transitions), 1)
        self._gradient_steps: int | None = None  # the model's own value while training is held back

    @property
    def refilling(self) -> bool:
        """Whether the buffer is still short of ``min_transitions``."""
        buffer: Any = self.model.replay_buffer
        return buffer.size() < self.min_transitions

    def _on_training_start(self) -> None:
        self._gradient_steps = int(self.model.gradient_steps)

    def _on_rollout_start(self) -> None:
        self._restore()

    def _on_step(self) -> bool:
        return True

    def _on_rollout_end(self) -> None:
        if self._gradient_steps is None:
            return
        if self.refilling:
            self.model.gradient_steps = 0  # SB3's learn() trains only for gradient_steps > 0
        else:
            self._restore()
            if self.verbose >= 1:
                print(f"replay buffer refilled at step {self.num_timesteps}: training goes on", flush=True)
            self._gradient_steps = None  # done: nothing more to hold back

    def _on_training_end(self) -> None:
        self._restore()

    def _restore(self) -> None:
        if self._gradient_steps is not None:
            self.model.gradient_steps = self._gradient_steps
