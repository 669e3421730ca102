"""How QMIX learns from the expert's steps while the callback trains: DQfD's margin loss, demonstrations, advice."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from sb3_qmix.expert.validation import check_fraction


class DemonstrationSettings:
    """DQfD (Hester et al. 2018) on the expert's data, installed on a QMIX model for one ``learn`` call.

    - the large-margin loss on steps whose expert joint action is known (played or advised), with
      weight ``margin_loss_weight`` (DQfD's lambda: a float, a schedule of SB3's progress remaining,
      or a float annealed to 0 over ``margin_loss_decay`` of training) and margin ``margin``;
    - a share ``expert_batch_share`` of every minibatch's transitions from *demonstrations*, the
      slots where the expert chose at least ``demo_threshold`` of the steps, which are kept from
      being overwritten up to ``protected_fraction`` of the buffer.

    :meth:`install` saves what it changes on the model and its buffer; :meth:`restore` puts it back.
    """

    def __init__(
        self,
        margin_loss_weight: float | Callable[[float], float] | None = 1.0,
        margin: float = 0.8,
        margin_loss_decay: float | None = None,
        expert_batch_share: float | None = 0.25,
        protected_fraction: float = 0.25,
        demo_threshold: float = 0.5,
    ) -> None:
        if (isinstance(margin_loss_weight, (int, float)) and margin_loss_weight < 0) or margin < 0:
            raise ValueError(f"margin_loss_weight and margin must be >= 0, got {margin_loss_weight}, {margin}.")
        if margin_loss_decay is not None:
            check_fraction("margin_loss_decay", margin_loss_decay, open_low=True)
        if expert_batch_share is not None:
            check_fraction("expert_batch_share", expert_batch_share)
        check_fraction("protected_fraction", protected_fraction)
        check_fraction("demo_threshold", demo_threshold, open_low=True)
        self.margin_loss_weight = margin_loss_weight
        self.margin = float(margin)
        self.margin_loss_decay = margin_loss_decay
        self.expert_batch_share = expert_batch_share
        self.protected_fraction = float(protected_fraction)
        self.demo_threshold = float(demo_threshold)
        self._saved: dict[str, Any] | None = None

    def install(self, model: Any) -> None:
        """Apply the settings to ``model`` (a QMIX) and its replay buffer, saving what they replace."""
        buffer = model.replay_buffer
        self._saved = dict(
            margin_loss_weight=model.margin_loss_weight,
            margin=model.margin,
            expert_batch_share=getattr(buffer, "expert_batch_share", 0.0),
            protected_fraction=getattr(buffer, "protected_fraction", 0.0),
            demo_threshold=getattr(buffer, "demo_threshold", 0.5),
        )
        model.margin = self.margin
        self.update_margin(model)
        if self.expert_batch_share is not None:
            buffer.expert_batch_share = self.expert_batch_share
        buffer.protected_fraction = self.protected_fraction
        buffer.set_demo_threshold(self.demo_threshold)

    def restore(self, model: Any) -> None:
        """Put back what :meth:`install` replaced."""
        if self._saved is None:
            return
        saved, self._saved = self._saved, None
        model.margin_loss_weight, model.margin = saved["margin_loss_weight"], saved["margin"]
        model.replay_buffer.expert_batch_share = saved["expert_batch_share"]
        model.replay_buffer.protected_fraction = saved["protected_fraction"]
        model.replay_buffer.set_demo_threshold(saved["demo_threshold"])

    def margin_weight(self, progress_remaining: float) -> float | None:
        """:return: the margin loss's weight at this point of training (``None``: the model's own)."""
        if self.margin_loss_weight is None:
            return None
        if callable(self.margin_loss_weight):
            return max(float(self.margin_loss_weight(progress_remaining)), 0.0)
        weight = float(self.margin_loss_weight)
        if self.margin_loss_decay is not None:
            weight *= max(1.0 - (1.0 - progress_remaining) / self.margin_loss_decay, 0.0)
        return max(weight, 0.0)

    def update_margin(self, model: Any) -> None:
        """Set ``model.margin_loss_weight`` from the schedule."""
        weight = self.margin_weight(float(getattr(model, "_current_progress_remaining", 1.0)))
        if weight is not None:
            model.margin_loss_weight = weight


def advice_labels(shape: tuple[int, int], advised: np.ndarray, actions: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """The expert's advice as step labels: its joint action where it was asked and answered, -1 elsewhere.

    :param shape: ``(n_envs, n_agents)``.
    :param advised: the advised envs.
    :param actions: ``(len(advised), n_agents)`` the expert's actions for them.
    :param ok: ``(len(advised),)`` which answers are valid.
    :return: ``(n_envs, n_agents)`` int64 labels (what ``replay_buffer.pending_labels`` takes).
    """
    labels = np.full(shape, -1, dtype=np.int64)
    labels[advised[ok]] = actions[ok]
    return labels
