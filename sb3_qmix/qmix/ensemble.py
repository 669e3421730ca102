"""An ensemble of QMIX mixers whose disagreement measures how unsure the learner is.

``QMIX(..., ensemble_size=K)`` trains ``K`` hypernetwork mixers beside the main one. They read the
same agent utilities and state as the main mixer and fit the same TD targets, each with its own
target copy and its own bootstrap resample of the stored episodes; the standard deviation of their
``Q_tot`` at the greedy joint action is the uncertainty an expert-exploration callback acts on.

Design choices (see the QMIX docstring for the user-facing summary):

- The members train on *detached* agent utilities with their own optimizer. The main QMIX update
  (agents + main mixer) is unchanged by ``ensemble_size``, and the ensemble measures disagreement
  about the *mixing* of the current utilities, which is what changes with unseen states.
- Bootstrap weights are ``Poisson(1)`` per (episode, member), drawn once when the episode enters
  the replay buffer (:class:`~sb3_qmix.common.buffers.EpisodeReplayBuffer`, ``n_bootstrap``).
  Poisson(1) counts are the online equivalent of resampling with replacement, the classical
  bootstrap; their mean is 1, so each member's loss has the scale of the main mixer's and no
  renormalisation is needed, whereas Bernoulli(0.5) masks halve each member's data and gradient.
  Fixing the weight per episode (not redrawing it per minibatch) matters: redrawn weights average
  out over the many replays of an episode and every member ends up fitting the same data.
- Cost: per update each member trains on ``batch_size`` episodes (QMIX: an eighth of its
  minibatch) resampled from the main minibatch by its weights, reusing the utilities the main
  update already computed; TD(lambda) targets use a loop-free form (:func:`sb3_qmix.qmix.returns.lambda_returns`).
  The ``K`` mixers are one module with stacked weights (:class:`StackedQMixer`): one batched
  product for the four state-reading layers of all members, then one per remaining layer.
  ``benchmarks/ensemble_cost.py`` measures the throughput against ``K=1`` and the stacked mixers
  against a Python loop over ``K`` mixers and ``vmap`` (figures in ``docs/results.md``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import torch as th
from stable_baselines3.common.utils import polyak_update
from torch import nn
from torch.nn import functional as F

from sb3_qmix.qmix.mixers import QMixer


class StackedQMixer(nn.Module):
    """``K`` independent :class:`~sb3_qmix.qmix.mixers.QMixer` networks evaluated as one batch.

    Same architecture as ``QMixer`` (two-layer hypernetworks for both mixing weights, a linear
    hypernetwork for the first bias, a two-layer ``V(s)``, ``abs`` weights, ELU), initialised like
    ``nn.Linear`` per member, applied with batched matrix products (``baddbmm``) over the member axis.

    All weights live in one ``(K, P)`` parameter, one row per member, split into the layers at
    each call. One tensor makes the optimizer step, the per-member gradient clipping and the target
    update a handful of tensor operations instead of a dozen per layer: on a CPU, with layers this
    small, per-operation overhead and not arithmetic decides the cost.

    :param n_members: number of mixers ``K``.
    :param n_agents: number of agents.
    :param state_dim: global state length.
    :param embed_dim: mixing width (EPyMARL: 32).
    :param hypernet_dim: hypernetwork hidden width (EPyMARL: 64).
    :param generator: random generator of the initialisation (``None``: torch's global one).
    """

    def __init__(
        self,
        n_members: int,
        n_agents: int,
        state_dim: int,
        embed_dim: int = 32,
        hypernet_dim: int = 64,
        generator: th.Generator | None = None,
    ) -> None:
        super().__init__()
        if n_members < 1:
            raise ValueError(f"n_members must be >= 1, got {n_members}.")
        K, N, S, E, H = n_members, n_agents, state_dim, embed_dim, hypernet_dim
        self.n_members, self.n_agents, self.state_dim, self.embed_dim, self.hypernet_dim = K, N, S, E, H
        # (fan_in, fan_out) of each stacked linear layer. The four layers that read the state are one
        # (S, 2H + 2E) matrix, one matmul; the others are named after QMixer's modules.
        self.state_layers: dict[str, int] = {"hyper_w1.0": H, "hyper_w2.0": H, "hyper_b2.0": E, "hyper_b1": E}
        self.layers: dict[str, tuple[int, int]] = {
            "state": (S, 2 * H + 2 * E),
            "hyper_w1.2": (H, N * E),
            "hyper_w2.2": (H, E),
            "hyper_b2.2": (E, 1),  # V(s)
        }
        self._sizes = [size for fan_in, fan_out in self.layers.values() for size in (fan_in * fan_out, fan_out)]
        self.flat = nn.Parameter(th.empty(K, sum(self._sizes)))
        self._view_cache: tuple[int, dict[str, tuple[th.Tensor, th.Tensor]]] | None = None
        self.reset_parameters(generator)

    def weights(self, flat: th.Tensor | None = None) -> dict[str, tuple[th.Tensor, th.Tensor]]:
        """Views of the layers: ``name -> (weight (K, fan_in, fan_out), bias (K, 1, fan_out))``.

        :param flat: ``(K', P)`` weights to split instead of this module's (e.g. online and target
            members stacked, to evaluate both in one pass).
        """
        if flat is not None:
            return self._split(flat)
        if not th.is_grad_enabled():
            # Acting runs this for a few rows every step, where building 15 views is a real share of
            # the time. Views see in-place updates (optimizer, polyak, load_state_dict); a new storage
            # (e.g. after .to(device)) has a new data_ptr and rebuilds them.
            key = self.flat.data_ptr()
            if self._view_cache is None or self._view_cache[0] != key:
                self._view_cache = (key, self._split(self.flat))
            return self._view_cache[1]
        return self._split(self.flat)

    def _split(self, flat: th.Tensor) -> dict[str, tuple[th.Tensor, th.Tensor]]:
        # split (one autograd node whose backward is one cat), not slicing: the backward of each
        # slice would zero-fill a full (K, P) gradient.
        chunks = flat.split(self._sizes, dim=1)
        K = flat.shape[0]
        return {
            name: (chunks[2 * i].view(K, fan_in, fan_out), chunks[2 * i + 1].view(K, 1, fan_out))
            for i, (name, (fan_in, fan_out)) in enumerate(self.layers.items())
        }

    def reset_parameters(self, generator: th.Generator | None = None) -> None:
        """``nn.Linear``'s default initialisation, ``U(-1/sqrt(fan_in), 1/sqrt(fan_in))``, per member and layer.

        :param generator: random generator (``None``: torch's global one).
        """
        with th.no_grad():
            for weight, bias in self.weights().values():
                bound = 1.0 / math.sqrt(weight.shape[1])
                weight.uniform_(-bound, bound, generator=generator)
                bias.uniform_(-bound, bound, generator=generator)

    def forward(self, agent_qs: th.Tensor, state: th.Tensor) -> th.Tensor:
        """Team values of every member for inputs shared by all members.

        :param agent_qs: ``(..., n_agents)`` utilities.
        :param state: ``(..., state_dim)`` global state.
        :return: ``(K, ...)`` team values.
        """
        K = self.n_members
        return self.forward_members(agent_qs.expand(K, *agent_qs.shape), state.expand(K, *state.shape))

    def forward_members(self, agent_qs: th.Tensor, state: th.Tensor, flat: th.Tensor | None = None) -> th.Tensor:
        """Team values when every member has inputs of its own (e.g. its own episodes).

        :param agent_qs: ``(K, ..., n_agents)`` utilities.
        :param state: ``(K, ..., state_dim)`` global states.
        :param flat: ``(K, P)`` weights to use instead of this module's (see :meth:`weights`).
        :return: ``(K, ...)`` team values.
        """
        w = self.weights(flat)
        K, N, E = agent_qs.shape[0], self.n_agents, self.embed_dim
        lead = agent_qs.shape[:-1]
        s = state.reshape(K, -1, state.shape[-1])  # (K, M, S)
        M = s.shape[1]
        qs = agent_qs.reshape(K, M, N, 1)

        def linear(name: str, x: th.Tensor) -> th.Tensor:  # member-wise x @ W + b: (K, M, in) -> (K, M, out)
            weight, bias = w[name]
            return th.baddbmm(bias, x, weight)

        h_w1, h_w2, h_v, b1 = linear("state", s).split(list(self.state_layers.values()), dim=-1)
        w1 = linear("hyper_w1.2", F.relu(h_w1)).abs().view(K, M, N, E)
        hidden = F.elu((qs * w1).sum(dim=2) + b1)  # (K, M, E)
        w2 = linear("hyper_w2.2", F.relu(h_w2)).abs()  # (K, M, E)
        v = linear("hyper_b2.2", F.relu(h_v)).squeeze(-1)  # (K, M)
        return ((hidden * w2).sum(dim=-1) + v).view(lead)

    def member(self, k: int) -> QMixer:
        """A standalone ``QMixer`` with member ``k``'s weights (for inspection and tests).

        :param k: member index.
        :return: a new ``QMixer`` computing ``self(agent_qs, state)[k]``.
        """
        mixer = QMixer(self.n_agents, self.state_dim, self.embed_dim, self.hypernet_dim).to(self.flat.device)
        modules = dict(mixer.named_modules())
        w = self.weights()
        blocks = {name: (weight[k], bias[k, 0]) for name, (weight, bias) in w.items() if name != "state"}
        state_w, state_b = w["state"][0][k], w["state"][1][k, 0]
        start = 0
        for name, width in self.state_layers.items():
            blocks[name] = (state_w[:, start : start + width], state_b[start : start + width])
            start += width
        with th.no_grad():
            for name, (weight, bias) in blocks.items():
                modules[name].weight.copy_(weight.T)
                modules[name].bias.copy_(bias)
        return mixer


def clip_grad_norm_per_member_(parameters: list[nn.Parameter], max_norm: float) -> th.Tensor:
    """Clip the gradient of each member (leading axis) to ``max_norm`` on its own.

    Clipping the stacked tensors as one vector would let one member's large gradient shrink the
    others' updates, coupling members that should be independent.

    :param parameters: stacked parameters, each ``(K, ...)``.
    :param max_norm: largest gradient norm per member.
    :return: ``(K,)`` gradient norms before clipping.
    """
    grads = [p.grad for p in parameters if p.grad is not None]
    if not grads:
        return th.zeros(0, device=parameters[0].device if parameters else None)
    norms = th.stack([g.flatten(1).norm(dim=1) for g in grads]).norm(dim=0)  # (K,)
    scale = (max_norm / (norms + 1e-6)).clamp(max=1.0)
    for g in grads:
        g.mul_(scale.view(-1, *([1] * (g.dim() - 1))))
    return norms


class BootstrapEnsemble(nn.Module):
    """What the bootstrapped ensembles share: their own seeded generators, per-member episode draws
    and the members' TD step (:class:`MixerEnsemble`, :class:`~sb3_qmix.qmix.heads.HeadEnsemble`).

    :param n_members: ensemble size ``K``.
    :param batch_size: episodes each member trains on per gradient step (``None``: all, weighted).
    :param seed: seed of the members' initialisation and episode draws (``None``: drawn from
        torch's global generator).
    """

    optimizer: th.optim.Optimizer

    def __init__(self, n_members: int, batch_size: int | None, seed: int | None) -> None:
        super().__init__()
        if batch_size is not None and batch_size < 1:
            raise ValueError(f"ensemble batch_size must be >= 1 or None, got {batch_size}.")
        self.n_members = n_members
        self.batch_size = batch_size
        self.seed = int(th.randint(2**62, ()).item()) if seed is None else int(seed)
        self._generators: dict[th.device, th.Generator] = {}

    @staticmethod
    def make_optimizer(
        parameters: list[nn.Parameter],
        lr: float,
        optimizer_class: type[th.optim.Optimizer],
        optimizer_kwargs: dict[str, Any] | None,
    ) -> th.optim.Optimizer:
        """The members' optimizer, the same for every ensemble type.

        Adam and AdamW default to their fused implementation (one kernel over the stacked member
        tensors), or to ``foreach`` where this torch has no fused kernel for the parameters'
        device; ``optimizer_kwargs`` can set either.

        :param parameters: the trained parameters, member axis first.
        :param lr: initial learning rate.
        :param optimizer_class: optimizer class (the policy's).
        :param optimizer_kwargs: optimizer keyword arguments.
        :return: the optimizer.
        """
        kwargs = dict(optimizer_kwargs or {})
        if optimizer_class not in (th.optim.Adam, th.optim.AdamW) or "fused" in kwargs or "foreach" in kwargs:
            return optimizer_class(parameters, lr=lr, **kwargs)  # type: ignore[call-arg]
        try:
            return optimizer_class(parameters, lr=lr, fused=True, **kwargs)  # type: ignore[call-arg]
        except RuntimeError:  # no fused kernel for this device in this torch
            return optimizer_class(parameters, lr=lr, foreach=True, **kwargs)  # type: ignore[call-arg]

    def _generator(self, device: th.device) -> th.Generator:
        if device not in self._generators:
            self._generators[device] = th.Generator(device=device).manual_seed(self.seed)
        return self._generators[device]

    def sample_episodes(self, weights: th.Tensor) -> th.Tensor | None:
        """Each member's episodes for this step: a resample of the minibatch by its bootstrap weights.

        Drawing ``batch_size`` episodes with probability proportional to member ``k``'s weights (with
        replacement) gives, in expectation, the gradient of its weighted loss over the whole minibatch.

        :param weights: ``(B, K)`` bootstrap weights of the minibatch episodes.
        :return: ``(K, batch_size)`` episode indices, or ``None`` to use all episodes, weighted.
        """
        if self.batch_size is None:
            return None
        # The small floor keeps a member whose weights are all zero in this batch on uniform draws.
        return th.multinomial(weights.T + 1e-6, self.batch_size, replacement=True, generator=self._generator(weights.device))

    def _td_step(
        self,
        q_tot: th.Tensor,
        targets: th.Tensor,
        filled: th.Tensor,
        weights: th.Tensor | None,
        max_grad_norm: float | None,
        parameters: list[nn.Parameter],
    ) -> float:
        """One optimizer step on the members' squared TD errors, ``(K, b, T)`` each.

        :return: the mean member loss.
        """
        mask = filled if weights is None else weights.unsqueeze(-1) * filled
        # Divided by the filled steps, not the weight sum: Poisson(1) weights have mean 1, so the
        # loss keeps the main mixer's scale, and a member that drew all zeros just skips the batch.
        n_filled = filled.flatten(1).sum(1).clamp(min=1.0)  # (K,)
        losses = ((q_tot - targets).pow(2) * mask).flatten(1).sum(1) / n_filled  # (K,)
        self.optimizer.zero_grad()
        losses.sum().backward()  # members share no parameters: the sum trains each on its own loss
        if max_grad_norm is not None:
            clip_grad_norm_per_member_(parameters, max_grad_norm)
        self.optimizer.step()
        return float(losses.mean().item())


class MixerEnsemble(BootstrapEnsemble):
    """``K`` bootstrapped QMIX mixers with target copies and an optimizer of their own.

    :param n_members: ensemble size ``K`` (>= 2 to measure disagreement).
    :param n_agents: number of agents.
    :param state_dim: global state length.
    :param embed_dim: mixing width.
    :param hypernet_dim: hypernetwork width.
    :param lr: initial learning rate (QMIX updates it with its schedule).
    :param optimizer_class: optimizer class (the policy's).
    :param optimizer_kwargs: optimizer keyword arguments.
    :param batch_size: episodes each member trains on per gradient step, drawn from the main
        minibatch in proportion to the member's bootstrap weights (``None``: all of them, weighted).
        Fewer is cheaper: the members' cost scales with it, and an estimate of disagreement needs
        less data than the main value; QMIX uses an eighth of its minibatch.
    :param seed: seed of the members' initialisation and episode draws, which use their own
        generator so that adding an ensemble leaves the main run's random draws unchanged
        (``None``: drawn from torch's global generator).
    """

    def __init__(
        self,
        n_members: int,
        n_agents: int,
        state_dim: int,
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
        self.members = StackedQMixer(n_members, n_agents, state_dim, embed_dim, hypernet_dim, generator=cpu)
        self.target = StackedQMixer(n_members, n_agents, state_dim, embed_dim, hypernet_dim, generator=cpu)
        self.target.load_state_dict(self.members.state_dict())
        self.target.requires_grad_(False)
        self.optimizer = self.make_optimizer(list(self.members.parameters()), lr, optimizer_class, optimizer_kwargs)

    def forward(self, agent_qs: th.Tensor, state: th.Tensor) -> th.Tensor:
        """:return: ``(K, ...)`` team values of the online members for ``(..., n_agents)`` utilities."""
        return self.members(agent_qs, state)

    def std(self, agent_qs: th.Tensor, state: th.Tensor) -> th.Tensor:
        """Disagreement of the members: the (Bessel-corrected) std over ``K`` of ``Q_tot``.

        :param agent_qs: ``(..., n_agents)`` utilities (e.g. at the greedy joint action).
        :param state: ``(..., state_dim)`` global state.
        :return: ``(...)`` standard deviations, in the units the mixers are trained in.
        """
        return self.members(agent_qs, state).std(dim=0)

    def update_target(self, tau: float) -> None:
        """Polyak-update the target members (``tau=1``: hard copy)."""
        polyak_update(self.members.parameters(), self.target.parameters(), tau)

    def train_step(
        self,
        q_taken: th.Tensor,
        q_next: th.Tensor,
        states: th.Tensor,
        filled: th.Tensor,
        td_targets: Callable[[th.Tensor], th.Tensor],
        weights: th.Tensor | None = None,
        max_grad_norm: float | None = 10.0,
    ) -> float:
        """One gradient step of all members on their TD losses.

        :param q_taken: ``(K, b, T, n_agents)`` detached utilities of the stored actions, per member.
        :param q_next: ``(K, b, T, n_agents)`` target utilities at the next actions.
        :param states: ``(K, b, T + 1, state_dim)`` states of those episodes.
        :param filled: ``(K, b, T)`` 1 on real steps.
        :param td_targets: maps the target members' ``(K, b, T)`` next values to TD targets.
        :param weights: ``(K, b)`` bootstrap weight of each episode for each member; ``None`` when the
            episodes were already resampled by :meth:`sample_episodes`.
        :param max_grad_norm: gradient clipping norm, per member (``None``: no clipping).
        :return: the mean member loss.
        """
        # Online and target members run as two passes, so that the backward covers the online half only.
        with th.no_grad():
            targets = td_targets(self.target.forward_members(q_next, states[:, :, 1:]))  # (K, b, T)
        q_tot = self.members.forward_members(q_taken, states[:, :, :-1])  # (K, b, T)
        return self._td_step(q_tot, targets, filled, weights, max_grad_norm, [self.members.flat])
