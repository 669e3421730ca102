"""Bootstrapped Q heads: an ensemble that can disagree about the agents' own values.

``QMIX(..., ensemble_size=K, ensemble_type="heads")`` trains ``K`` linear Q heads on the features of
the shared agent network (everything before its last layer, :meth:`AgentNetwork.features`),
each with its own QMIX hypernetwork mixer, target copies and ``Poisson(1)`` bootstrap weights per
stored episode (Bootstrapped DQN, Osband et al. 2016; as an uncertainty gate for advice: RCMP,
Da Silva et al. 2020). Each member is a full double-Q QMIX learner over those features: its own
utilities pick its next actions, its target head and mixer evaluate them.

Compared with :class:`~sb3_qmix.qmix.ensemble.MixerEnsemble`, whose members all mix the *same*
agent utilities and so can only disagree about mixing, the heads give every member its own
per-agent utilities: members disagree where the data does not pin down what an agent's action is
worth. Like the mixer ensemble, the members read detached features with an optimizer of their
own, so the main QMIX update is unchanged by the ensemble.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import torch as th
from stable_baselines3.common.utils import polyak_update
from torch import nn

from sb3_qmix.qmix.ensemble import BootstrapEnsemble, StackedQMixer


class StackedQHeads(nn.Module):
    """``K`` independent linear layers ``features -> utilities``, applied as one batched product.

    :param n_members: number of heads ``K``.
    :param n_features: feature width (the agent network's last hidden width).
    :param n_actions: actions per agent.
    :param generator: random generator of the initialisation (``nn.Linear``'s, per head).
    """

    def __init__(self, n_members: int, n_features: int, n_actions: int, generator: th.Generator | None = None) -> None:
        super().__init__()
        self.weight = nn.Parameter(th.empty(n_members, n_features, n_actions))
        self.bias = nn.Parameter(th.empty(n_members, 1, n_actions))
        bound = 1.0 / math.sqrt(n_features)
        with th.no_grad():
            self.weight.uniform_(-bound, bound, generator=generator)
            self.bias.uniform_(-bound, bound, generator=generator)

    def forward(self, features: th.Tensor) -> th.Tensor:
        """:param features: ``(K, ..., F)`` per-member features. :return: ``(K, ..., n_actions)`` utilities."""
        K, lead = features.shape[0], features.shape[1:-1]
        out = th.baddbmm(self.bias, features.reshape(K, -1, features.shape[-1]), self.weight)  # (K, M, A)
        return out.view(K, *lead, -1)


class HeadEnsemble(BootstrapEnsemble):
    """``K`` bootstrapped (Q head, QMIX mixer) pairs with target copies and an optimizer of their own.

    The interface mirrors :class:`~sb3_qmix.qmix.ensemble.MixerEnsemble` (both are
    :class:`~sb3_qmix.qmix.ensemble.BootstrapEnsemble`: ``n_members``, ``batch_size``,
    ``optimizer``, :meth:`sample_episodes`; and :meth:`update_target`), with
    :meth:`std` and :meth:`train_step` taking agent features instead of utilities.

    :param n_members: ensemble size ``K`` (>= 2 to measure disagreement).
    :param n_agents: number of agents.
    :param state_dim: global state length.
    :param n_features: agent feature width.
    :param n_actions: actions per agent.
    :param embed_dim: mixing width.
    :param hypernet_dim: hypernetwork width.
    :param lr: initial learning rate (QMIX updates it with its schedule).
    :param optimizer_class: optimizer class (the policy's).
    :param optimizer_kwargs: optimizer keyword arguments.
    :param batch_size: episodes each member trains on per gradient step (``None``: all, weighted).
    :param seed: seed of the members' initialisation and episode draws (their own generator).
    """

    def __init__(
        self,
        n_members: int,
        n_agents: int,
        state_dim: int,
        n_features: int,
        n_actions: int,
        embed_dim: int = 32,
        hypernet_dim: int = 64,
        lr: float = 5e-4,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
        batch_size: int | None = None,
        seed: int | None = None,
    ) -> None:
        super().__init__(n_members, batch_size, seed)
        cpu = self._generator(th.device("cpu"))
        self.heads = StackedQHeads(n_members, n_features, n_actions, generator=cpu)
        self.mixers = StackedQMixer(n_members, n_agents, state_dim, embed_dim, hypernet_dim, generator=cpu)
        self.target_heads = StackedQHeads(n_members, n_features, n_actions, generator=cpu)
        self.target_mixers = StackedQMixer(n_members, n_agents, state_dim, embed_dim, hypernet_dim, generator=cpu)
        self.target_heads.load_state_dict(self.heads.state_dict())
        self.target_mixers.load_state_dict(self.mixers.state_dict())
        self.target_heads.requires_grad_(False)
        self.target_mixers.requires_grad_(False)
        self.optimizer = self.make_optimizer(self.online_parameters(), lr, optimizer_class, optimizer_kwargs)

    def online_parameters(self) -> list[nn.Parameter]:
        """Trained parameters, each with the member axis first."""
        return [self.heads.weight, self.heads.bias, self.mixers.flat]

    def std(self, features: th.Tensor, actions: th.Tensor, state: th.Tensor) -> th.Tensor:
        """Disagreement of the members about the team value of the given joint actions.

        :param features: ``(..., n_agents, F)`` agent features.
        :param actions: ``(..., n_agents)`` joint actions (e.g. the learner's greedy ones).
        :param state: ``(..., state_dim)`` global state.
        :return: ``(...)`` Bessel-corrected std over ``K`` of ``Q_tot``, in trained units.
        """
        K = self.n_members
        q = self.heads(features.expand(K, *features.shape))  # (K, ..., N, A)
        q_taken = q.gather(-1, actions.expand(K, *actions.shape).unsqueeze(-1)).squeeze(-1)  # (K, ..., N)
        return self.mixers.forward_members(q_taken, state.expand(K, *state.shape)).std(dim=0)

    def update_target(self, tau: float) -> None:
        """Polyak-update the target heads and mixers (``tau=1``: hard copy)."""
        online = [*self.heads.parameters(), *self.mixers.parameters()]
        target = [*self.target_heads.parameters(), *self.target_mixers.parameters()]
        polyak_update(online, target, tau)

    def train_step(
        self,
        features: th.Tensor,
        target_features: th.Tensor,
        actions: th.Tensor,
        next_mask: th.Tensor,
        states: th.Tensor,
        filled: th.Tensor,
        td_targets: Callable[[th.Tensor], th.Tensor],
        weights: th.Tensor | None = None,
        max_grad_norm: float | None = 10.0,
    ) -> float:
        """One gradient step of all members on their own double-Q TD losses.

        :param features: ``(K, b, T + 1, N, F)`` detached online agent features of each member's episodes.
        :param target_features: ``(K, b, T, N, F)`` target-network features at the next steps.
        :param actions: ``(K, b, T, N)`` stored actions.
        :param next_mask: ``(K, b, T, N, A)`` bool available actions at the next steps.
        :param states: ``(K, b, T + 1, state_dim)``.
        :param filled: ``(K, b, T)`` 1 on real steps.
        :param td_targets: maps the target members' ``(K, b, T)`` next values to TD targets.
        :param weights: ``(K, b)`` bootstrap weights (``None`` when the episodes were resampled).
        :param max_grad_norm: gradient clipping norm per member (``None``: no clipping).
        :return: the mean member loss.
        """
        q = self.heads(features)  # (K, b, T+1, N, A)
        with th.no_grad():
            next_actions = q[:, :, 1:].detach().masked_fill(~next_mask, -1e9).argmax(dim=-1)  # own double Q
            q_next = self.target_heads(target_features).gather(-1, next_actions.unsqueeze(-1)).squeeze(-1)
            targets = td_targets(self.target_mixers.forward_members(q_next, states[:, :, 1:]))  # (K, b, T)
        q_taken = q[:, :, :-1].gather(-1, actions.unsqueeze(-1)).squeeze(-1)  # (K, b, T, N)
        q_tot = self.mixers.forward_members(q_taken, states[:, :, :-1])  # (K, b, T)
        return self._td_step(q_tot, targets, filled, weights, max_grad_norm, self.online_parameters())
