"""Agent networks shared by all agents: per-agent observation (+ one-hot id) -> utilities Q_i.

Every network maps one time step ``obs (B, n_agents, obs_dim)`` and a hidden state to
``q (B, n_agents, n_actions)``; batch rows never interact (each row is one env at one step),
and agents never see each other's inputs, so execution stays decentralised.
"""

from __future__ import annotations

import torch as th
from torch import nn
from torch.nn import functional as F

from sb3_qmix.envs.entities import EntityLayout, chunk_layout, layout_size


class AgentNetwork(nn.Module):
    """Base class. Subclasses set ``recurrent`` and implement :meth:`forward`."""

    recurrent = False
    agent_ids: th.Tensor  # buffers, declared for type checkers (register_buffer sets them)

    def __init__(self, obs_dim: int, n_agents: int, n_actions: int) -> None:
        super().__init__()
        self.obs_dim, self.n_agents, self.n_actions = obs_dim, n_agents, n_actions
        self.register_buffer("agent_ids", th.eye(n_agents), persistent=False)

    def with_ids(self, obs: th.Tensor) -> th.Tensor:
        """Append the one-hot agent id: ``(B, n_agents, obs_dim) -> (B, n_agents, obs_dim + n_agents)``."""
        return th.cat([obs, self.agent_ids.expand(obs.shape[0], -1, -1)], dim=-1)

    def initial_state(self, batch_size: int) -> th.Tensor:
        """Hidden state at episode start, ``(batch_size, n_agents, state_size)`` (size 0 if not recurrent)."""
        return th.zeros(batch_size, self.n_agents, self.state_size, device=self.agent_ids.device)

    @property
    def state_size(self) -> int:
        """Width of the hidden state carried between steps (0: none)."""
        return 0

    @property
    def q_layer(self) -> nn.Linear:
        """The last layer, features -> utilities (bootstrapped heads replicate it)."""
        raise NotImplementedError

    def features(self, obs: th.Tensor, hidden: th.Tensor | None = None) -> tuple[th.Tensor, th.Tensor | None]:
        """Everything before :attr:`q_layer`.

        :param obs: ``(B, n_agents, obs_dim)``.
        :param hidden: ``(B, n_agents, state_size)`` for recurrent networks.
        :return: ``(B, n_agents, q_layer.in_features)`` features and the next hidden state.
        """
        raise NotImplementedError

    def forward(self, obs: th.Tensor, hidden: th.Tensor | None = None) -> tuple[th.Tensor, th.Tensor | None]:
        """
        :param obs: ``(B, n_agents, obs_dim)``.
        :param hidden: ``(B, n_agents, state_size)`` for recurrent networks.
        :return: ``q (B, n_agents, n_actions)`` and the next hidden state.
        """
        feat, hidden = self.features(obs, hidden)
        return self.q_layer(feat), hidden

    def features_sequence(self, obs: th.Tensor) -> th.Tensor:
        """:meth:`features` over whole episodes from a zero hidden state.

        :param obs: ``(B, T, n_agents, obs_dim)``.
        :return: ``(B, T, n_agents, n_features)``.
        """
        B, T = obs.shape[:2]
        if not self.recurrent:
            feat, _ = self.features(obs.reshape(B * T, self.n_agents, self.obs_dim))  # time folds into the batch
            return feat.view(B, T, self.n_agents, -1)
        hidden = self.initial_state(B)
        feats = []
        for t in range(T):  # unroll over time; the batch axis stays the batch axis
            feat, hidden = self.features(obs[:, t], hidden)
            feats.append(feat)
        return th.stack(feats, dim=1)

    def forward_sequence(self, obs: th.Tensor) -> th.Tensor:
        """Utilities over whole episodes from a zero hidden state.

        :param obs: ``(B, T, n_agents, obs_dim)``.
        :return: ``(B, T, n_agents, n_actions)``.
        """
        return self.q_layer(self.features_sequence(obs))


class MlpAgent(AgentNetwork):
    """Feed-forward agent (EPyMARL's default QMIX agent): two hidden ReLU layers.

    :param hidden_dim: width of the hidden layers.
    """

    def __init__(self, obs_dim: int, n_agents: int, n_actions: int, hidden_dim: int = 64) -> None:
        super().__init__(obs_dim, n_agents, n_actions)
        self.net = nn.Sequential(
            nn.Linear(obs_dim + n_agents, hidden_dim),
            nn.ReLU(),
            nn.Linear(hidden_dim, hidden_dim),
            nn.ReLU(),
            nn.Linear(hidden_dim, n_actions),
        )

    @property
    def q_layer(self) -> nn.Linear:
        return self.net[-1]  # type: ignore[return-value]

    def features(self, obs: th.Tensor, hidden: th.Tensor | None = None) -> tuple[th.Tensor, th.Tensor | None]:
        return self.net[:-1](self.with_ids(obs)), hidden


class RnnAgent(AgentNetwork):
    """Recurrent agent of the QMIX paper: ``Linear -> ReLU -> GRU (or LSTM) cell -> Linear``.

    The LSTM's ``(h, c)`` travel as one tensor ``[h | c]`` so every hidden state is one array.

    :param hidden_dim: recurrent width.
    :param rnn_type: ``"gru"`` or ``"lstm"``.
    """

    recurrent = True

    def __init__(self, obs_dim: int, n_agents: int, n_actions: int, hidden_dim: int = 64, rnn_type: str = "gru") -> None:
        super().__init__(obs_dim, n_agents, n_actions)
        if rnn_type not in ("gru", "lstm"):
            raise ValueError(f"rnn_type must be 'gru' or 'lstm', got {rnn_type!r}.")
        self.hidden_dim, self.rnn_type = hidden_dim, rnn_type
        self.fc_in = nn.Linear(obs_dim + n_agents, hidden_dim)
        self.cell: nn.Module = nn.GRUCell(hidden_dim, hidden_dim) if rnn_type == "gru" else nn.LSTMCell(hidden_dim, hidden_dim)
        self.fc_out = nn.Linear(hidden_dim, n_actions)

    @property
    def state_size(self) -> int:
        return self.hidden_dim * (2 if self.rnn_type == "lstm" else 1)

    @property
    def q_layer(self) -> nn.Linear:
        return self.fc_out

    def features(self, obs: th.Tensor, hidden: th.Tensor | None = None) -> tuple[th.Tensor, th.Tensor | None]:
        B = obs.shape[0]
        if hidden is None:
            hidden = self.initial_state(B)
        x = F.relu(self.fc_in(self.with_ids(obs))).reshape(B * self.n_agents, self.hidden_dim)  # (B*N, H)
        h_in = hidden.reshape(B * self.n_agents, self.state_size)
        if self.rnn_type == "gru":
            h = self.cell(x, h_in)
            new_hidden = h
        else:
            h, c = self.cell(x, (h_in[:, : self.hidden_dim], h_in[:, self.hidden_dim :]))
            new_hidden = th.cat([h, c], dim=-1)
        return h.view(B, self.n_agents, self.hidden_dim), new_hidden.view(B, self.n_agents, self.state_size)


class EntityAttentionBlock(nn.Module):
    """One post-norm Transformer encoder block over a handful of entity tokens.

    Written out (not ``nn.TransformerEncoderLayer``) so the last block can compute only the
    first token's output, which is all the Q head reads: exact, and it removes the ``L x L``
    attention and the feed-forward on the other tokens (``benchmarks/attention.py``).

    :param embed_dim: token width.
    :param n_heads: attention heads (must divide ``embed_dim``).
    """

    def __init__(self, embed_dim: int, n_heads: int) -> None:
        super().__init__()
        if embed_dim % n_heads:
            raise ValueError(f"embed_dim={embed_dim} must be divisible by n_heads={n_heads}.")
        self.n_heads, self.head_dim = n_heads, embed_dim // n_heads
        self.qkv = nn.Linear(embed_dim, 3 * embed_dim)
        self.out = nn.Linear(embed_dim, embed_dim)
        self.norm1, self.norm2 = nn.LayerNorm(embed_dim), nn.LayerNorm(embed_dim)
        self.ff = nn.Sequential(nn.Linear(embed_dim, 2 * embed_dim), nn.ReLU(), nn.Linear(2 * embed_dim, embed_dim))

    def forward(self, x: th.Tensor, first_only: bool = False) -> th.Tensor:
        """
        :param x: ``(M, n_tokens, embed_dim)``; attention mixes tokens within a row only.
        :param first_only: return only the first token's output, ``(M, 1, embed_dim)``.
        :return: ``(M, n_tokens, embed_dim)``, or ``(M, 1, embed_dim)`` with ``first_only``.
        """
        M, L, E = x.shape
        H, d = self.n_heads, self.head_dim
        if first_only:
            # One query per row: project it alone, then broadcast-multiply and sum (no tiny batched
            # matmuls), with the softmax over a non-innermost axis, which CPU kernels vectorise well.
            w, b = self.qkv.weight, self.qkv.bias
            q = F.linear(x[:, 0], w[:E], b[:E]).view(M, 1, H, d)
            k, v = F.linear(x, w[E:], b[E:]).view(M, L, 2, H, d).unbind(2)  # each (M, L, H, d)
            x = x[:, :1]
            scores = (q * k).sum(-1) * d**-0.5  # (M, L, H)
            attended = (th.softmax(scores, dim=1).unsqueeze(-1) * v).sum(1).reshape(M, 1, E)  # (M, 1, E)
        else:
            q, k, v = self.qkv(x).view(M, L, 3, H, d).unbind(2)  # each (M, L, H, d)
            scores = th.einsum("mqhd,mkhd->mhqk", q, k) * d**-0.5  # (M, H, L, L)
            attended = th.einsum("mhqk,mkhd->mqhd", th.softmax(scores, dim=-1), v).reshape(M, L, E)
        x = self.norm1(x + self.out(attended))
        return self.norm2(x + self.ff(x))


class AttnAgent(AgentNetwork):
    """Self-attention over the entity tokens of each agent's *own* observation (TransfQMIX-style).

    Each entity group of the layout (for simple_spread: self, landmarks, other agents,
    communication) has its own linear embedding; a learned token built from the one-hot agent
    id is prepended, the tokens go through a Transformer encoder, and the id token's output
    feeds the Q head. Attention is over the entities of one agent at one step: never across
    agents, envs, time or minibatch rows. With one layer (the default) the block runs folded into
    per-agent weights (:meth:`_folded_features`): the same function, without materialising tokens.

    :param entity_layout: groups ``(name, count, size)``; fixed-size chunks when ``None``.
    :param embed_dim: token width.
    :param n_heads: attention heads.
    :param n_layers: encoder layers.
    :param hidden_dim: width of the Q head.
    """

    token_membership: th.Tensor
    token_to_feature: th.Tensor

    def __init__(
        self,
        obs_dim: int,
        n_agents: int,
        n_actions: int,
        entity_layout: EntityLayout | None = None,
        embed_dim: int = 32,
        n_heads: int = 4,
        n_layers: int = 1,
        hidden_dim: int = 64,
    ) -> None:
        super().__init__(obs_dim, n_agents, n_actions)
        self.layout = tuple(entity_layout) if entity_layout else chunk_layout(obs_dim)
        self.padded_dim = max(layout_size(self.layout), obs_dim)
        self.embeds = nn.ModuleList(nn.Linear(size, embed_dim) for _, _, size in self.layout)
        self.id_embed = nn.Linear(n_agents, embed_dim)
        self.encoder = nn.Sequential(*(EntityAttentionBlock(embed_dim, n_heads) for _ in range(n_layers)))
        self.head = nn.Sequential(nn.Linear(embed_dim, hidden_dim), nn.ReLU(), nn.Linear(hidden_dim, n_actions))
        # The folded path (:meth:`_folded_features`) reads an augmented observation: the features,
        # then a constant 1 per entity (its embedding bias) and one for the id token. Each augmented
        # feature belongs to one token (slot 0: the id token, slot 1 + i: entity i).
        sizes = [size for _, count, size in self.layout for _ in range(count)]
        slots = [1 + slot for slot, size in enumerate(sizes) for _ in range(size)][:obs_dim]
        slots += [1] * (obs_dim - len(slots))  # features no entity reads (their folded weights are 0)
        slots += [1 + slot for slot in range(len(sizes))] + [0]
        membership = F.one_hot(th.tensor(slots), 1 + len(sizes)).float()  # (obs_dim + n_entities + 1, n_tokens)
        self.register_buffer("token_membership", membership, persistent=False)
        # (n_tokens * n_heads, n_aug * n_heads) 0/1: copies each token's attention weight onto its
        # augmented features (a matmul: cheaper than an index_select, and so is its backward).
        self.register_buffer("token_to_feature", th.kron(membership.T.contiguous(), th.eye(n_heads)), persistent=False)
        #: compute with :meth:`_folded_features` (one layer only); False: :meth:`_token_features`
        self.fold = n_layers == 1

    @property
    def n_entities(self) -> int:
        """Entity tokens per agent observation (the id token not counted)."""
        return sum(count for _, count, _ in self.layout)

    def tokens(self, obs: th.Tensor) -> th.Tensor:
        """Entity tokens: ``(M, obs_dim) -> (M, n_entities, embed_dim)`` (the id token is prepended by forward)."""
        if self.padded_dim > obs.shape[-1]:
            obs = F.pad(obs, (0, self.padded_dim - obs.shape[-1]))
        out, start = [], 0
        for (_, count, size), embed in zip(self.layout, self.embeds, strict=True):
            group = obs[:, start : start + count * size].reshape(obs.shape[0], count, size)  # (M, count, size)
            out.append(embed(group))
            start += count * size
        return th.cat(out, dim=1)

    @property
    def q_layer(self) -> nn.Linear:
        return self.head[-1]  # type: ignore[return-value]

    def features(self, obs: th.Tensor, hidden: th.Tensor | None = None) -> tuple[th.Tensor, th.Tensor | None]:
        if self.fold:
            return self._folded_features(obs), hidden
        return self._token_features(obs), hidden

    def _token_features(self, obs: th.Tensor) -> th.Tensor:
        """The encoder over materialised tokens (any number of layers): ``(B, N, obs_dim) -> (B, N, hidden_dim)``."""
        B = obs.shape[0]
        flat = obs.reshape(B * self.n_agents, self.obs_dim)  # each (env, agent) row is its own sequence
        ids = self.id_embed(self.agent_ids).repeat(B, 1).unsqueeze(1)  # (B*N, 1, E)
        x = th.cat([ids, self.tokens(flat)], dim=1)  # (B*N, 1 + n_entities, E)
        for i, block in enumerate(self.encoder):
            x = block(x, first_only=i == len(self.encoder) - 1)
        return self.head[:-1](x[:, 0]).view(B, self.n_agents, -1)

    def _folded_weights(self) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """Per-agent weights of :meth:`_folded_features`, from the parameters.

        :return: the logit map ``(N, n_aug, n_tokens * H)``, the attention map ``(N, n_aug * H, E)``
            and its bias ``(N, 1, E)`` (the id-token residual included).
        """
        block: EntityAttentionBlock = self.encoder[0]  # type: ignore[assignment]
        N, D = self.n_agents, self.obs_dim
        H, d = block.n_heads, block.head_dim
        E = H * d
        per_slot = [embed for (_, count, _), embed in zip(self.layout, self.embeds, strict=True) for _ in range(count)]
        w_ent = th.cat([embed.weight for embed in per_slot], 1)[:, :D]  # (E, D); zero-padded features drop out
        w_ent = F.pad(w_ent, (0, D - w_ent.shape[1]))  # features past the layout: read by no entity
        b_ent = th.stack([embed.bias for embed in per_slot], 1)  # (E, Le)
        x0 = self.id_embed(self.agent_ids)  # (N, E): the id tokens
        # token_t = columns[n] @ (token t's augmented features), for the id token and every entity
        columns = th.cat([w_ent.expand(N, E, D), b_ent.expand(N, *b_ent.shape), x0.unsqueeze(-1)], 2)  # (N, E, n_aug)
        w_q, w_k, w_v = block.qkv.weight.view(3, H, d, E).unbind(0)  # each (H, d, E)
        b_q, b_v = block.qkv.bias.view(3, H, d)[[0, 2]]
        q = th.einsum("hde,ne->nhd", w_q, x0) + b_q  # (N, H, d): the one query, the id token's
        u = th.einsum("nhd,hde->neh", q, w_k) * d**-0.5  # (N, E, H): logit_h(token) = token . u[n, :, h] + const
        per_feature = th.einsum("nej,neh->njh", columns, u)  # (N, n_aug, H)
        n_tokens = self.token_membership.shape[1]
        logit_map = (per_feature.unsqueeze(2) * self.token_membership.view(1, -1, n_tokens, 1)).flatten(2)
        w_ov = th.einsum("ehd,hdf->hef", block.out.weight.view(E, H, d), w_v)  # (H, E, E): out proj of head h's values
        att_map = th.einsum("hef,nfj->njhe", w_ov, columns).flatten(1, 2)  # (N, n_aug * H, E)
        # The value bias passes through (the attention weights sum to 1); the id token is the residual.
        att_bias = (block.out(b_v.reshape(E)) + x0).unsqueeze(1)  # (N, 1, E)
        return logit_map, att_map, att_bias

    def _folded_features(self, obs: th.Tensor) -> th.Tensor:
        """The one-block encoder with its linear maps folded into the weights: same function, no tokens.

        With one block the query and the residual stream are the id token, a constant per agent,
        and every key and value is a linear map of one token's features. So the attention logits
        are one linear map per agent of the observation (with a constant 1 per token for the
        biases), and the attention output is one linear map of the attention-weighted features:
        the per-row work shrinks from ``1 + n_entities`` tokens of ``embed_dim`` to a few
        ``obs_dim``-wide products. The key bias adds a per-agent, per-head constant to the logits,
        which the softmax removes. :meth:`_token_features` computes the same values.

        :param obs: ``(B, n_agents, obs_dim)``.
        :return: ``(B, n_agents, hidden_dim)``.
        """
        block: EntityAttentionBlock = self.encoder[0]  # type: ignore[assignment]
        B, N, _ = obs.shape
        H, n_aug, n_tokens = block.n_heads, *self.token_membership.shape
        # Folded at every call (a few small products), never cached: SB3's polyak_update writes the
        # target network's .data, which no parameter version counter records.
        logit_map, att_map, att_bias = self._folded_weights()
        # Agent-major rows, so each agent's weights apply as one batched matmul.
        aug = th.cat([obs.transpose(0, 1), obs.new_ones(N, B, n_tokens)], dim=2)  # (N, B, n_aug)
        logits = th.bmm(aug, logit_map).view(N, B, n_tokens, H)
        p = th.softmax(logits, dim=2).view(N, B, n_tokens * H)  # attention over the tokens, per head
        weighted = (p @ self.token_to_feature).view(N, B, n_aug, H) * aug.unsqueeze(-1)  # (N, B, n_aug, H)
        x = th.baddbmm(att_bias, weighted.view(N, B, n_aug * H), att_map).transpose(0, 1)  # (B, N, E)
        x = block.norm1(x)
        x = block.norm2(x + block.ff(x))
        return self.head[:-1](x)
