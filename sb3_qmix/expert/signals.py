"""Candidate gate signals beside the ensemble std, and the scores that compare them.

A gate signal maps the adapter's batched Dict observation to one number per env: the higher, the
more the env should be handed to the expert. :meth:`sb3_qmix.QMIX.predict_uncertainty` (the
ensemble std of ``Q_tot``) is the gate's signal today; ``benchmarks/gate_quality.py`` scores it
and the signals here against the regret of :mod:`sb3_qmix.expert.regret`:

- :func:`per_agent_std`: the largest disagreement of the ensemble about one agent's share;
- :func:`greedy_value_and_gap`: the learner's own value and action gap (references, no ensemble);
- :class:`GridNovelty`: count-based novelty of the agents' and the food's grid cells (LBF);
- :class:`ExpertAdvantageModel`: a classifier of "the expert beats the learner here", trained
  on the states where the expert was asked, labelled by the expert's own advantage there.

:func:`roc_auc`, :func:`stratified_auc` and :func:`top_precision` score a signal against binary labels.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable

import numpy as np
import torch as th
from scipy.stats import rankdata

from sb3_qmix.envs.grid_states import lbf_layout


def roc_auc(scores: np.ndarray, labels: np.ndarray) -> float:
    """ROC-AUC by the rank-sum (Mann-Whitney U) identity, ties counted half.

    :param scores: ``(n,)`` signal values (higher: more likely positive).
    :param labels: ``(n,)`` binary labels.
    :return: the AUC in ``[0, 1]`` (0.5: a random signal), NaN when one class is empty.
    """
    scores, labels = np.asarray(scores, dtype=np.float64).reshape(-1), np.asarray(labels).reshape(-1).astype(bool)
    if scores.shape != labels.shape:
        raise ValueError(f"scores {scores.shape} and labels {labels.shape} differ in length. Fix: one label per score.")
    n_pos, n_neg = int(labels.sum()), int((~labels).sum())
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    ranks = rankdata(scores)
    return float((ranks[labels].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


def stratified_auc(scores: np.ndarray, labels: np.ndarray, strata: np.ndarray) -> float:
    """ROC-AUC over the (positive, negative) pairs of the same stratum only (e.g. the same stage of an episode).

    A signal that only tells early states from late ones scores 0.5 here when the strata are stages.

    :param scores: ``(n,)`` signal values.
    :param labels: ``(n,)`` binary labels.
    :param strata: ``(n,)`` stratum of each state.
    :return: the pair-weighted mean of the strata's AUCs (NaN when no stratum has both classes).
    """
    labels, strata = np.asarray(labels).reshape(-1).astype(bool), np.asarray(strata).reshape(-1)
    total, pairs = 0.0, 0
    for s in np.unique(strata):
        m = strata == s
        n = int(labels[m].sum()) * int((~labels[m]).sum())
        if n:
            total += roc_auc(np.asarray(scores).reshape(-1)[m], labels[m]) * n
            pairs += n
    return total / pairs if pairs else float("nan")


def top_precision(scores: np.ndarray, labels: np.ndarray, fraction: float) -> float:
    """Share of positives among the ``fraction`` of states with the highest scores (what a gate at that rate picks).

    ``ceil(fraction * n)`` states are picked; states tied at the cut-off score enter with equal
    weight, so a constant signal scores the base rate (as a random gate does on average).

    :param scores: ``(n,)`` signal values.
    :param labels: ``(n,)`` binary labels.
    :param fraction: share of states picked, in ``(0, 1]``.
    :return: the precision of the picks.
    """
    if not 0.0 < fraction <= 1.0:
        raise ValueError(f"fraction must be in (0, 1], got {fraction}. Fix: e.g. 0.05 or 0.2.")
    scores, labels = np.asarray(scores, dtype=np.float64).reshape(-1), np.asarray(labels).reshape(-1).astype(bool)
    if scores.shape != labels.shape or scores.size == 0:
        raise ValueError(f"scores {scores.shape} and labels {labels.shape}: need one label per score, at least one.")
    k = int(np.ceil(fraction * scores.size - 1e-9))
    cut = np.sort(scores)[::-1][k - 1]
    above, tied = scores > cut, scores == cut
    n_tied_picked = k - int(above.sum())  # the tied states share the remaining picks
    positives = labels[above].sum() + n_tied_picked * labels[tied].mean()
    return float(positives / k)


def per_agent_std(model: th.nn.Module, observation: dict[str, np.ndarray]) -> np.ndarray:
    """Max over agents of the ensemble's std about one agent's share of ``Q_tot``, in env reward units.

    - Head ensemble (``ensemble_type="heads"``): the std over heads of each agent's own utility
      at the learner's greedy action (each head has its own utilities).
    - Mixer ensemble (``"mixers"``): the members share the utilities, so the agent's share is its
      *contribution* to each member's team value: ``Q_tot^k(q*) - Q_tot^k(q*_{-i}, mean_a q_i(a))``,
      member ``k``'s value at the greedy utilities minus its value when agent ``i``'s utility is
      replaced by the mean over its available actions; the std over ``k`` of that.

    :param model: a :class:`~sb3_qmix.QMIX` with an ensemble (``ensemble_size >= 2``), feed-forward policy.
    :param observation: the adapter's Dict observation, batched ``(n_envs, ...)``.
    :return: ``(n_envs,)`` values.
    """
    from sb3_qmix.qmix.heads import HeadEnsemble
    from sb3_qmix.qmix.policies import MASKED_Q

    ensemble = getattr(model, "ensemble", None)
    if ensemble is None:
        raise ValueError("per_agent_std needs an ensemble. Fix: build QMIX with ensemble_size >= 2.")
    obs, mask = model._obs_tensors(observation)
    state = th.as_tensor(np.asarray(observation["state"], dtype=np.float32), device=model.device)
    with th.no_grad():
        _, _, q, features = model.policy.act_with_features(obs, mask, model._hidden_from(None, obs.shape[0]))
        greedy = q.masked_fill(~mask, MASKED_Q).argmax(dim=-1)  # (B, N)
        K = ensemble.n_members
        if isinstance(ensemble, HeadEnsemble):
            qk = ensemble.heads(features.expand(K, *features.shape))  # (K, B, N, A)
            taken = qk.gather(-1, greedy.expand(K, *greedy.shape).unsqueeze(-1)).squeeze(-1)  # (K, B, N)
            spread = taken.std(dim=0)  # (B, N)
        else:
            q_greedy = q.gather(-1, greedy.unsqueeze(-1)).squeeze(-1)  # (B, N)
            q_mean = (q * mask).sum(-1) / mask.sum(-1).clamp(min=1)  # (B, N) mean over available actions
            full = ensemble.members(q_greedy, state)  # (K, B)
            n_agents = q_greedy.shape[-1]
            spread = th.stack(
                [
                    (full - ensemble.members(th.where(th.arange(n_agents) == i, q_mean, q_greedy), state)).std(dim=0)
                    for i in range(n_agents)
                ],
                dim=-1,
            )  # (B, N)
        return spread.amax(dim=-1).cpu().numpy() * model._q_unit()


def greedy_value_and_gap(model: th.nn.Module, observation: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """The learner's own view of a state: its team value and its smallest action gap.

    :param model: a :class:`~sb3_qmix.QMIX` with a feed-forward policy.
    :param observation: the adapter's Dict observation, batched ``(n_envs, ...)``.
    :return: ``Q_tot`` of the main mixer at the greedy joint action (env reward units) and the
        smallest over agents of the gap between its best and second-best available utility
        (``inf`` for an agent with one action), both ``(n_envs,)``.
    """
    from sb3_qmix.qmix.action_gap import action_gap
    from sb3_qmix.qmix.policies import MASKED_Q

    obs, mask = model._obs_tensors(observation)
    state = th.as_tensor(np.asarray(observation["state"], dtype=np.float32), device=model.device)
    with th.no_grad():
        _, _, q, _ = model.policy.act_with_features(obs, mask, model._hidden_from(None, obs.shape[0]))
        value = model.policy.mixer(q.masked_fill(~mask, MASKED_Q).amax(dim=-1), state)
        unit = model._q_unit()
        return value.cpu().numpy() * unit, action_gap(q, mask).cpu().numpy() * unit


def lbf_cells(state: np.ndarray, n_agents: int) -> tuple[tuple[tuple[int, int], ...], tuple[tuple[int, int], ...]]:
    """The agents' cells (env order) and the remaining food's cells (sorted) of one LBF global state."""
    _, _, foods, players = lbf_layout(state, n_agents)
    agents = tuple((int(round(float(r))), int(round(float(c)))) for r, c, _ in players)
    food = tuple(sorted((int(round(float(r))), int(round(float(c)))) for r, c, level in foods if level > 0))
    return agents, food


class GridNovelty:
    """Count-based novelty of LBF states, ``1 / sqrt(1 + n)`` of the count ``n`` of a state's key.

    Three keys (``key=``), from fine to coarse:

    - ``"cells"``: the agents' cells and the remaining food's cells, exactly (a new food layout is
      new even where the agents stand where they stood before);
    - ``"offsets"``: per agent, its offsets (row, col) to each remaining food and to the other
      agents, translation-invariant; the state's novelty is its least-visited agent's;
    - ``"nearest"``: per agent, its offset to its nearest remaining food and the number of foods
      left (least-visited agent's, as for ``"offsets"``).

    :param n_agents: number of agents in the states.
    :param key: ``"cells"``, ``"offsets"`` or ``"nearest"``.
    """

    KEYS = ("cells", "offsets", "nearest")

    def __init__(self, n_agents: int, key: str = "cells") -> None:
        if key not in self.KEYS:
            raise ValueError(f"key must be one of {self.KEYS}, got {key!r}.")
        self.n_agents, self.key = int(n_agents), key
        self.counts: Counter = Counter()

    def keys(self, state: np.ndarray) -> list[tuple]:
        """The count keys of one global state (one for ``"cells"``, one per agent for the others)."""
        agents, food = lbf_cells(state, self.n_agents)
        if self.key == "cells":
            return [(agents, food)]
        out: list[tuple] = []
        for i, (r, c) in enumerate(agents):
            if self.key == "nearest":
                offsets = sorted(((fr - r, fc - c) for fr, fc in food), key=lambda o: (abs(o[0]) + abs(o[1]), o))
                out.append((i, offsets[0] if offsets else None, len(food)))
                continue
            to_food = tuple(sorted((fr - r, fc - c) for fr, fc in food))
            to_agents = tuple((ar - r, ac - c) for j, (ar, ac) in enumerate(agents) if j != i)
            out.append((i, to_food, to_agents))
        return out

    def update(self, states: Iterable[np.ndarray]) -> None:
        """Count the states (rows of ``(n, state_dim)``)."""
        for state in states:
            self.counts.update(self.keys(state))

    def __call__(self, states: np.ndarray) -> np.ndarray:
        """:return: ``(n,)`` novelties of the rows of ``states`` (1 for a key never counted)."""
        states = np.atleast_2d(states)
        return np.array([max(1.0 / np.sqrt(1.0 + self.counts[k]) for k in self.keys(s)) for s in states])


def lbf_features(states: np.ndarray, steps: np.ndarray, n_agents: int, max_steps: int = 50) -> np.ndarray:
    """Features of LBF states for :class:`ExpertAdvantageModel`, shape ``(n, d)``.

    Per state: the share of the episode left, the number of foods left, and per (agent, food slot)
    the Manhattan distance (scaled by the grid's size; -1 for eaten food), and per food the sum of
    the agents' levels within distance 1 against the food's level. Relations only, not the cells:
    with the raw state vector among the inputs the model learnt the episodes it was trained on (on
    LBF 8x8 at 150k steps: train AUC 1.0, held-out AUC 0.48-0.64 against 0.86-0.89 without).

    :param states: ``(n, state_dim)`` LBF global states.
    :param steps: ``(n,)`` steps already taken in the episode.
    :param n_agents: number of agents.
    :param max_steps: episode length.
    """
    rows = []
    for state, t in zip(np.atleast_2d(states), np.asarray(steps).reshape(-1), strict=True):
        n_rows, n_cols, foods, players = lbf_layout(state, n_agents)
        size = float(n_rows + n_cols)
        alive = foods[:, 2] > 0
        dist = np.abs(players[:, None, :2] - foods[None, :, :2]).sum(-1) / size  # (N, F)
        dist = np.where(alive[None], dist, -1.0)
        near = (np.abs(players[:, None, :2] - foods[None, :, :2]).sum(-1) <= 1) & alive[None]
        loadable = (players[:, 2:3] * near).sum(0) - foods[:, 2]  # (F,) levels around minus food level
        rows.append(np.concatenate([[1.0 - t / max_steps, alive.sum()], dist.ravel(), loadable]))
    return np.asarray(rows, dtype=np.float32)


class ExpertAdvantageModel:
    """A small MLP classifier of "the expert beats the learner here", to gate on its probability.

    Trained on the states where the expert was asked, each labelled by the expert's own
    advantage there (regret > 0, :func:`sb3_qmix.expert.regret.regret_labels`): a cheap expert
    labels its advantage by playing from a copy of the state. Inputs are standardised with the
    training set's mean and std.

    :param hidden: hidden width (two layers).
    :param epochs: full-batch Adam steps.
    :param weight_decay: L2 penalty (AdamW).
    :param seed: seed of the initialisation.
    """

    def __init__(self, hidden: int = 32, epochs: int = 200, weight_decay: float = 0.1, seed: int = 0) -> None:
        self.hidden, self.epochs, self.weight_decay, self.seed = hidden, epochs, weight_decay, seed
        self.net: th.nn.Module | None = None
        self._mean: np.ndarray | None = None
        self._std: np.ndarray | None = None

    def fit(self, features: np.ndarray, labels: np.ndarray) -> ExpertAdvantageModel:
        """Fit on ``(n, d)`` features and ``(n,)`` binary labels; returns ``self``."""
        x = np.asarray(features, dtype=np.float32)
        y = np.asarray(labels, dtype=np.float32).reshape(-1)
        if x.shape[0] != y.shape[0] or x.shape[0] < 2:
            raise ValueError(f"need one label per feature row and at least 2 rows, got {x.shape} and {y.shape}.")
        self._mean, self._std = x.mean(0), x.std(0) + 1e-6
        gen = th.Generator().manual_seed(self.seed)
        d = x.shape[1]
        net = th.nn.Sequential(
            th.nn.Linear(d, self.hidden), th.nn.ReLU(), th.nn.Linear(self.hidden, self.hidden), th.nn.ReLU(),
            th.nn.Linear(self.hidden, 1),
        )  # fmt: skip
        with th.no_grad():
            for p in net.parameters():
                p.uniform_(-1.0 / np.sqrt(max(p.shape[-1], 1)), 1.0 / np.sqrt(max(p.shape[-1], 1)), generator=gen)
        opt = th.optim.AdamW(net.parameters(), lr=3e-3, weight_decay=self.weight_decay)
        xt, yt = th.as_tensor((x - self._mean) / self._std), th.as_tensor(y)
        pos = float(yt.mean())
        pos_weight = th.tensor((1.0 - pos) / max(pos, 1e-6))  # balance the classes
        for _ in range(self.epochs):
            opt.zero_grad()
            loss = th.nn.functional.binary_cross_entropy_with_logits(net(xt).squeeze(-1), yt, pos_weight=pos_weight)
            loss.backward()
            opt.step()
        self.net = net
        return self

    def logit(self, features: np.ndarray) -> np.ndarray:
        """:return: ``(n,)`` log-odds that the expert beats the learner (what to gate on: no ties from a saturated sigmoid)."""
        if self.net is None or self._mean is None or self._std is None:
            raise RuntimeError("ExpertAdvantageModel used before fit. Fix: call fit(features, labels) first.")
        x = (np.asarray(features, dtype=np.float32) - self._mean) / self._std
        with th.no_grad():
            return self.net(th.as_tensor(x)).squeeze(-1).double().numpy()

    def predict(self, features: np.ndarray) -> np.ndarray:
        """:return: ``(n,)`` probabilities that the expert beats the learner."""
        return 1.0 / (1.0 + np.exp(-self.logit(features)))
