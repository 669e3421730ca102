"""Mixing networks: combine per-agent utilities Q_i into the team value Q_tot."""

from __future__ import annotations

import torch as th
from torch import nn
from torch.nn import functional as F


class VDNMixer(nn.Module):
    """Value decomposition (Sunehag et al., 2018): ``Q_tot = sum_i Q_i``; ignores the state."""

    def forward(self, agent_qs: th.Tensor, state: th.Tensor) -> th.Tensor:
        """
        :param agent_qs: ``(..., n_agents)`` utilities of the chosen actions.
        :param state: ``(..., state_dim)`` global state (unused).
        :return: ``(...)`` team values.
        """
        return agent_qs.sum(dim=-1)


class QMixer(nn.Module):
    """QMIX monotonic mixer (Rashid et al., 2018).

    A one-hidden-layer network over the agent utilities whose weights come from hypernetworks
    on the global state; ``abs`` keeps them non-negative, so ``dQ_tot / dQ_i >= 0`` and the
    per-agent argmax is the joint argmax. Two-layer hypernetworks, ELU hidden activation and a
    state-dependent bias ``V(s)`` as in the paper (and EPyMARL).

    :param n_agents: number of agents.
    :param state_dim: length of the global state.
    :param embed_dim: width of the mixing layer (EPyMARL: 32).
    :param hypernet_dim: width of the hypernetworks' hidden layer (EPyMARL: 64).
    """

    def __init__(self, n_agents: int, state_dim: int, embed_dim: int = 32, hypernet_dim: int = 64) -> None:
        super().__init__()
        self.n_agents, self.embed_dim = n_agents, embed_dim
        self.hyper_w1 = nn.Sequential(
            nn.Linear(state_dim, hypernet_dim), nn.ReLU(), nn.Linear(hypernet_dim, n_agents * embed_dim)
        )
        self.hyper_b1 = nn.Linear(state_dim, embed_dim)
        self.hyper_w2 = nn.Sequential(nn.Linear(state_dim, hypernet_dim), nn.ReLU(), nn.Linear(hypernet_dim, embed_dim))
        self.hyper_b2 = nn.Sequential(nn.Linear(state_dim, embed_dim), nn.ReLU(), nn.Linear(embed_dim, 1))

    def forward(self, agent_qs: th.Tensor, state: th.Tensor) -> th.Tensor:
        """
        :param agent_qs: ``(..., n_agents)`` utilities of the chosen actions.
        :param state: ``(..., state_dim)`` global state.
        :return: ``(...)`` team values.
        """
        lead = agent_qs.shape[:-1]
        qs = agent_qs.reshape(-1, self.n_agents, 1)  # (M, n_agents, 1)
        s = state.reshape(-1, state.shape[-1])  # (M, state_dim)
        w1 = self.hyper_w1(s).abs().view(-1, self.n_agents, self.embed_dim)  # (M, n_agents, embed)
        # Broadcast-and-sum instead of bmm: a batch of 1 x n_agents matrices is overhead-bound in bmm.
        hidden = F.elu((qs * w1).sum(dim=1) + self.hyper_b1(s))  # (M, embed)
        w2 = self.hyper_w2(s).abs()  # (M, embed)
        q_tot = (hidden * w2).sum(dim=1) + self.hyper_b2(s).squeeze(-1)  # (M,)
        return q_tot.view(lead)


def make_mixer(kind: str, n_agents: int, state_dim: int, embed_dim: int = 32, hypernet_dim: int = 64) -> nn.Module:
    """Build a mixer by name.

    :param kind: ``"qmix"`` or ``"vdn"``.
    :param n_agents: number of agents.
    :param state_dim: global state length.
    :param embed_dim: QMIX mixing width.
    :param hypernet_dim: QMIX hypernetwork width.
    :return: the mixer module.
    """
    if kind == "qmix":
        return QMixer(n_agents, state_dim, embed_dim, hypernet_dim)
    if kind == "vdn":
        return VDNMixer()
    raise ValueError(f"Unknown mixer {kind!r}. Fix: use 'qmix' or 'vdn'.")
