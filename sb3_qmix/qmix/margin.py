"""DQfD's supervised large-margin loss (Hester et al. 2018) on QMIX's agent utilities."""

from __future__ import annotations

import torch as th

from sb3_qmix.qmix.policies import MASKED_Q


def large_margin_loss(q: th.Tensor, actions: th.Tensor, mask: th.Tensor, weights: th.Tensor, margin: float) -> th.Tensor:
    """``max_a [Q_i(o, a) + l(a_E, a)] - Q_i(o, a_E)`` on the steps whose expert joint action is known.

    ``l = margin`` for ``a != a_E`` and 0 for ``a_E``, over available actions: the loss is 0 once the
    expert's action leads all others by the margin, and it pushes ``Q_i(o, a_E)`` up (and the
    others down) until then.

    :param q: ``(B, T, N, A)`` utilities.
    :param actions: ``(B, T, N)`` the expert's actions (anything on unlabelled steps).
    :param mask: ``(B, T, N, A)`` bool available actions.
    :param weights: ``(B, T)`` 1 on labelled steps (0 elsewhere and on padding).
    :param margin: ``l(a_E, a)`` for ``a != a_E`` (DQfD: 0.8), in the units the utilities are trained in.
    :return: the mean over expert agent-steps (0 when the batch holds none).
    """
    margins = th.full_like(q, margin).scatter_(-1, actions.unsqueeze(-1), 0.0)
    best = (q + margins).masked_fill(~mask, MASKED_Q).max(dim=-1).values  # (B, T, N)
    q_expert = q.gather(-1, actions.unsqueeze(-1)).squeeze(-1)  # (B, T, N)
    per_step = (best - q_expert).mean(dim=-1)  # (B, T)
    return (per_step * weights).sum() / weights.sum().clamp(min=1.0)
