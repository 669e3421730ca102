"""DQfD's supervised large-margin loss (Hester et al. 2018) on QMIX's agent utilities."""

from __future__ import annotations

import torch as th

from sb3_qmix.qmix.policies import MASKED_Q


def large_margin_loss(
    q: th.Tensor,
    actions: th.Tensor,
    mask: th.Tensor,
    weights: th.Tensor,
    margin: float,
    ties: th.Tensor | None = None,
) -> th.Tensor:
    """``max_a [Q_i(o, a) + l(a)] - max_{a in G} Q_i(o, a)`` on the steps whose expert joint action is known.

    ``G`` is the set of the expert's good actions: its own action ``a_E``, plus its ties (actions it
    rates as good, where it says so). ``l = margin`` outside ``G`` and 0 inside, over available
    actions. With ``G = {a_E}`` this is DQfD's loss: 0 once the expert's action leads all others by
    the margin. With ties it is 0 once the best of ``G`` leads every action outside it, so the
    learner is not pushed off a move as good as the one the expert's tie-break picked.

    :param q: ``(B, T, N, A)`` utilities.
    :param actions: ``(B, T, N)`` the expert's actions (anything on unlabelled steps).
    :param mask: ``(B, T, N, A)`` bool available actions.
    :param weights: ``(B, T)`` 1 on labelled steps (0 elsewhere and on padding).
    :param margin: ``l(a)`` for ``a`` outside ``G`` (DQfD: 0.8), in the units the utilities are trained in.
    :param ties: ``(B, T, N, A)`` bool actions as good as the expert's (``None`` or all False: none).
    :return: the mean over expert agent-steps (0 when the batch holds none).
    """
    good = th.zeros_like(mask).scatter_(-1, actions.unsqueeze(-1), True)
    if ties is not None:
        good = good | (ties & mask)
    best = (q + margin * (~good).to(q.dtype)).masked_fill(~mask, MASKED_Q).max(dim=-1).values  # (B, T, N)
    q_good = q.masked_fill(~good, MASKED_Q).max(dim=-1).values  # (B, T, N)
    per_step = (best - q_good).mean(dim=-1)  # (B, T)
    return (per_step * weights).sum() / weights.sum().clamp(min=1.0)
