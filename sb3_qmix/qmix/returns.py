"""TD(lambda) targets over padded episode batches."""

from __future__ import annotations

import torch as th


def lambda_returns(
    rewards: th.Tensor, terminated: th.Tensor, filled: th.Tensor, q_next: th.Tensor, gamma: float, td_lambda: float
) -> th.Tensor:
    """TD(lambda) targets over ``(rows, T)`` episodes without a loop over time.

    The recursion (pymarl2's TD(lambda); the last filled step of a slot bootstraps from Q alone)
    ``G_t = r_t + gamma (1 - d_t) [(1 - lambda) Q_t + lambda (h_t G_{t+1} + (1 - h_t) Q_t)]``, with
    ``h_t`` whether step ``t + 1`` is filled, is linear, ``G_t = a_t + c_t G_{t+1}``, so
    ``G_t = sum_{k >= t} (prod_{t <= j < k} c_j) a_k``: one cumulative product over a ``(T, T)``
    triangle per row instead of a Python loop over ``T`` (the ensemble needs targets for ``K``
    members on every update, where such a loop would cost more than the members themselves).

    :param rewards: ``(R, T)`` (scaled) rewards.
    :param terminated: ``(R, T)`` 1 where the episode really ended.
    :param filled: ``(R, T)`` 1 on real steps.
    :param q_next: ``(R, T)`` bootstrap values ``Q_tot_target(s_{t+1})``.
    :param gamma: discount.
    :param td_lambda: lambda in [0, 1].
    :return: ``(R, T)`` targets.
    """
    not_done = 1.0 - terminated
    if td_lambda == 0.0:
        return rewards + gamma * not_done * q_next
    T = rewards.shape[1]
    has_next = th.cat([filled[:, 1:], th.zeros_like(filled[:, :1])], dim=1)  # (R, T)
    a = rewards + gamma * not_done * (1.0 - td_lambda * has_next) * q_next  # (R, T)
    c = gamma * td_lambda * not_done * has_next  # (R, T)
    upper = th.ones(T, T, dtype=th.bool, device=rewards.device).triu()  # [t, j]: j >= t
    # P[r, t, j] = prod_{t <= i <= j} c_i for j >= t (1 below the diagonal).
    P = th.where(upper, c.unsqueeze(1), th.ones_like(c).unsqueeze(1)).cumprod(dim=2)  # (R, T, T)
    # M[r, t, k] = prod_{t <= j < k} c_j for k >= t, else 0.
    M = th.cat([th.ones_like(P[:, :, :1]), P[:, :, :-1]], dim=2) * upper
    return (M * a.unsqueeze(1)).sum(dim=2)
