"""The glue between QMIX and its uncertainty ensemble: building it, its std, and its step on each minibatch."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch as th

from sb3_qmix.qmix.ensemble import MixerEnsemble
from sb3_qmix.qmix.heads import HeadEnsemble
from sb3_qmix.qmix.policies import MASKED_Q, QMIXPolicy, masked_argmax
from sb3_qmix.qmix.returns import lambda_returns

Ensemble = MixerEnsemble | HeadEnsemble


def build_ensemble(kind: str, size: int, policy: QMIXPolicy, batch_size: int, overrides: dict[str, Any]) -> Ensemble:
    """``size`` members beside ``policy``: mixers (``kind="mixers"``) or bootstrapped Q heads (``"heads"``).

    By default the members take the policy's widths and optimizer and an eighth of the minibatch's
    episodes each (which keeps ``K=5`` cheap: ``benchmarks/ensemble_cost.py``); they are always
    hypernetwork mixers, also beside a VDN main mixer, which has no weights to disagree on.

    :param kind: ``"mixers"`` or ``"heads"``.
    :param size: members ``K``.
    :param policy: the QMIX policy.
    :param batch_size: QMIX's minibatch size in episodes.
    :param overrides: keyword arguments of the ensemble class (``lr``, ``seed``, QMIX's ``ensemble_kwargs``).
    :return: the ensemble (on the CPU).
    """
    kwargs: dict[str, Any] = dict(
        embed_dim=policy.mixer_embed_dim,
        hypernet_dim=policy.hypernet_dim,
        optimizer_class=policy.optimizer_class,
        optimizer_kwargs=policy.optimizer_kwargs,
        batch_size=max(batch_size // 8, 1),
    )
    kwargs.update(overrides)  # (seed: its own generator, so the main run draws the same numbers with or without it)
    if kind == "heads":
        n_features = policy.agent_net.q_layer.in_features
        return HeadEnsemble(size, policy.n_agents, policy.state_dim, n_features, policy.n_actions, **kwargs)
    return MixerEnsemble(size, policy.n_agents, policy.state_dim, **kwargs)


def ensemble_std(ensemble: Ensemble, q: th.Tensor, features: th.Tensor, mask: th.Tensor, state: th.Tensor) -> th.Tensor:
    """The members' std of ``Q_tot`` at the greedy joint action, in trained Q units: ``(n_envs,)``.

    :param ensemble: the ensemble.
    :param q: ``(n_envs, N, A)`` the main agents' utilities.
    :param features: ``(n_envs, N, F)`` their features (read by Q heads).
    :param mask: ``(n_envs, N, A)`` bool available actions.
    :param state: ``(n_envs, state_dim)`` global states.
    """
    if isinstance(ensemble, HeadEnsemble):
        return ensemble.std(features, masked_argmax(q, mask), state)
    q_greedy = q.masked_fill(~mask, MASKED_Q).amax(dim=-1)  # (n_envs, N) utilities of the greedy actions
    return ensemble.std(q_greedy, state)


def member_batches(
    ensemble: Ensemble, batch: Any, returns: dict[str, Any], *tensors: th.Tensor
) -> tuple[tuple[th.Tensor, ...], Callable[[th.Tensor], th.Tensor], th.Tensor | None]:
    """Give each member its episodes: a bootstrap resample of the minibatch, or all of it weighted.

    :param ensemble: the ensemble.
    :param batch: the sampled :class:`~sb3_qmix.common.buffers.EpisodeBatch`.
    :param returns: ``gamma``, ``td_lambda``, ``reward_scale`` and ``device`` of the TD targets.
    :param tensors: ``(B, ...)`` per-episode tensors to hand out.
    :return: the tensors as ``(K, b, ...)``, the members' TD-target function ``(K, b, T) -> (K, b, T)``,
        and the ``(K, B)`` member weights (``None`` when resampled).
    """
    K, (B, T) = ensemble.n_members, batch.rewards.shape
    device = th.device(returns["device"])
    weights = batch.bootstrap
    if weights is None:  # a buffer without stored weights (e.g. loaded from a K=1 run): draw them now
        weights = th.poisson(th.ones(B, K, device=device), generator=ensemble._generator(device))
    per_episode = (*tensors, batch.rewards * returns["reward_scale"], batch.terminated, batch.filled)
    idx = ensemble.sample_episodes(weights)  # (K, b) or None
    if idx is not None:  # each member's own episodes: (B, ...) -> (K, b, ...)
        out = tuple(x[idx] for x in per_episode)
        member_weights = None
    else:  # every member on all episodes, weighted
        out = tuple(x.expand(K, *x.shape) for x in per_episode)
        member_weights = weights.T  # (K, B)
    rewards, terminated, filled = out[-3:]

    def td_targets(q_tot_next: th.Tensor) -> th.Tensor:  # (K, b, T) -> (K, b, T)
        # Members folded into the batch axis: the same lambda_returns as the main update's, on (K * b, T).
        r, d, f, q = (x.reshape(-1, T) for x in (rewards, terminated, filled, q_tot_next))
        return lambda_returns(r, d, f, q, gamma=returns["gamma"], td_lambda=returns["td_lambda"]).view(K, -1, T)

    return out[:-3], td_targets, member_weights


def train_ensemble_step(
    ensemble: Ensemble,
    batch: Any,
    q_taken: th.Tensor,
    q_next: th.Tensor,
    features: th.Tensor,
    target_features: th.Tensor,
    returns: dict[str, Any],
    max_grad_norm: float | None,
) -> float:
    """One step of the ensemble on the batch the main update just used.

    Mixers fit ``r + gamma * (1 - terminated) * Q_tot_target_k(q_next, s')`` with the main target's
    utilities ``q_next`` at the double-Q next actions and their own target mixers; Q heads fit their
    own utilities on the agents' features. Each member sees its own bootstrap resample of the
    minibatch episodes (:func:`member_batches`).

    :param ensemble: the ensemble.
    :param batch: the sampled :class:`~sb3_qmix.common.buffers.EpisodeBatch`.
    :param q_taken: ``(B, T, N)`` detached utilities of the stored actions.
    :param q_next: ``(B, T, N)`` target utilities at the next actions.
    :param features: ``(B, T + 1, N, F)`` detached online agent features.
    :param target_features: ``(B, T, N, F)`` target agent features at the next steps.
    :param returns: see :func:`member_batches`.
    :param max_grad_norm: gradient clipping norm (``None``: none).
    :return: the members' mean loss.
    """
    if isinstance(ensemble, HeadEnsemble):
        tensors, td_targets, weights = member_batches(
            ensemble, batch, returns, features, target_features, batch.actions, batch.action_mask[:, 1:], batch.state,
            batch.filled,
        )  # fmt: skip
        return ensemble.train_step(*tensors, td_targets, weights, max_grad_norm)
    (q_taken, q_next, states, filled), td_targets, weights = member_batches(
        ensemble, batch, returns, q_taken, q_next, batch.state, batch.filled
    )
    return ensemble.train_step(q_taken, q_next, states, filled, td_targets, weights, max_grad_norm)
