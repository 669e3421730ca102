"""The learner's own near-ties: how close each agent's two best actions are (a gate signal needing no ensemble)."""

from __future__ import annotations

import torch as th

from sb3_qmix.qmix.policies import MASKED_Q


def action_gap(q: th.Tensor, mask: th.Tensor) -> th.Tensor:
    """The smallest gap over agents between an agent's best and second-best available utility.

    Where an agent's two best actions nearly tie, its greedy policy dithers; measured on LBF
    (``benchmarks/gate_quality.py --task lbf``), that is where handing steps to the expert pays.

    :param q: ``(B, N, A)`` utilities.
    :param mask: ``(B, N, A)`` bool available actions.
    :return: ``(B,)`` gaps in the utilities' units (``inf`` where every agent has one action).
    """
    top2 = q.masked_fill(~mask, MASKED_Q).topk(2, dim=-1).values  # (B, N, 2)
    single = top2[..., 1] <= MASKED_Q / 2  # the second best is a masked action
    gaps = th.where(single, th.full_like(top2[..., 0], float("inf")), top2[..., 0] - top2[..., 1])
    return gaps.amin(dim=-1)


def near_tie_score(gap: th.Tensor, eps: float = 1e-6) -> th.Tensor:
    """``1 / (gap + eps)``: a positive score, larger where the learner is nearer a tie (0 for an infinite gap)."""
    return 1.0 / (gap + eps)
