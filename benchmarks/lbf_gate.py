"""Gate quality on LBF: which signal finds the states where handing over to ``LbfPlanner`` pays?

Helper of ``benchmarks/gate_quality.py --task lbf`` (see its docstring for the commands). For one
checkpoint of the LBF expert arm (a runner checkpoint folder with ``model.zip`` and
``replay_buffer.pkl``, or a run's final ``model.zip``):

1. play ``episodes`` greedy episodes of the learner on one ``make_ma_vec_env`` adapter, seeded
   ``seed, seed + 1, ...``, keeping a ``deepcopy`` of the env at every state;
2. label every state with its regret (:func:`sb3_qmix.expert.regret.regret_labels`: the planner
   for ``expert_steps`` steps then the learner, against the learner alone); the learner-alone arm
   must replay the recorded episode exactly (checked: the copies are exact);
3. score each signal by ROC-AUC for ``regret > 0`` and the precision of its top 5% and 20%.
"""

from __future__ import annotations

import pickle
import time
from pathlib import Path
from typing import Any

import numpy as np
from scipy.stats import spearmanr

from sb3_qmix import QMIX
from sb3_qmix.envs import make_ma_vec_env
from sb3_qmix.expert.regret import collect_greedy_states, regret_labels, stack
from sb3_qmix.expert.signals import (
    ExpertAdvantageModel,
    GridNovelty,
    greedy_value_and_gap,
    lbf_features,
    per_agent_std,
    roc_auc,
    stratified_auc,
    top_precision,
)
from sb3_qmix.planners import LbfPlanner

LBF_ENV = "lbforaging:Foraging-8x8-2p-2f-coop-v3"


def unwrap_adapter(vec: Any) -> Any:
    """The :class:`~sb3_qmix.envs.ParallelEnvAdapter` inside slot 0 of a ``make_ma_vec_env`` VecEnv (no Monitor)."""
    env = vec.envs[0]
    while not hasattr(env, "parallel_env") and hasattr(env, "env"):
        env = env.env
    if not hasattr(env, "parallel_env"):
        raise TypeError(
            f"slot 0 holds {type(env).__name__}, not the adapter. Fix: build it with make_ma_vec_env(..., vectorized=False)."
        )
    return env


def buffer_states(path: Path) -> np.ndarray:
    """Every stored state of a saved :class:`~sb3_qmix.common.buffers.EpisodeReplayBuffer`, ``(n, state_dim)``."""
    with open(path, "rb") as f:
        buffer = pickle.load(f)
    steps = np.arange(buffer.state.shape[1])[None, :] < buffer.lengths[:, None]  # written steps of each slot
    return buffer.state[steps]


def scores(
    signal: np.ndarray, positive: np.ndarray, episode: np.ndarray, step: np.ndarray, n_boot: int = 200, seed: int = 0
) -> dict[str, Any]:
    """AUC (95% interval: episodes resampled), AUC within 10-step stages of the episode, top-5% / top-20% precision."""
    rng = np.random.default_rng(seed)
    episodes = np.unique(episode)
    rows = [np.flatnonzero(episode == e) for e in episodes]
    boot = []
    for _ in range(n_boot):
        idx = np.concatenate([rows[i] for i in rng.integers(0, len(rows), len(rows))])
        boot.append(roc_auc(signal[idx], positive[idx]))
    return dict(
        auc=roc_auc(signal, positive),
        auc_same_stage=stratified_auc(signal, positive, step // 10),
        auc_ci=[float(np.nanpercentile(boot, 2.5)), float(np.nanpercentile(boot, 97.5))],
        top5=top_precision(signal, positive, 0.05),
        top20=top_precision(signal, positive, 0.20),
    )


def cross_fit_advantage(
    features: np.ndarray, positive: np.ndarray, episode: np.ndarray, train_mask: np.ndarray, seed: int = 0
) -> np.ndarray:
    """Held-out log-odds of :class:`ExpertAdvantageModel`, two folds split by episode parity.

    Each fold's model is trained on the other fold's states where ``train_mask`` is set (the
    states where the expert was asked) and scores this fold's states, so no state is scored by a
    model that saw it, nor a state of an episode it saw.
    """
    out = np.zeros(len(positive))
    fold = episode % 2
    for k in (0, 1):
        train = (fold != k) & train_mask
        model = ExpertAdvantageModel(seed=seed).fit(features[train], positive[train])
        out[fold == k] = model.logit(features[fold == k])
    return out


def measure(
    model_path: Path,
    buffer_path: Path | None,
    episodes: int = 100,
    expert_steps: int = 5,
    seed: int = 50_000,
    ask_rate: float = 0.2,
) -> dict[str, Any]:
    """Label the learner's greedy states of one checkpoint with their regret and score every signal.

    :param model_path: the checkpoint's ``model.zip``.
    :param buffer_path: its ``replay_buffer.pkl`` (the novelty counts; ``None``: no novelty rows).
    :param episodes: greedy episodes played (every state is scored).
    :param expert_steps: ``k``, steps the planner drives in the regret's expert arm.
    :param seed: seed of the first episode.
    :param ask_rate: share of states where the expert is asked, for the advantage model's training set.
    :return: ``n_states``, ``base_rate``, ``greedy_return`` (over the episodes), ``replay_exact``,
        per signal its scores (``signals``), and the per-state arrays (``arrays``: regret, episode,
        step, state, the advantage model's features and every signal).
    """
    start = time.perf_counter()
    model = QMIX.load(model_path, device="cpu")
    vec = make_ma_vec_env(LBF_ENV, n_envs=1, seed=seed, vectorized=False)
    env = unwrap_adapter(vec)
    greedy = collect_greedy_states(env, model, episodes, seed=seed)
    labels = regret_labels(greedy.envs, greedy.observations, model, LbfPlanner(), expert_steps)
    regret = labels.regret
    positive = regret > 0
    replay_exact = float(np.isclose(labels.learner, np.asarray(greedy.to_go)).mean())
    obs = stack(greedy.observations)
    n_agents = obs["obs"].shape[1]
    episode, step = np.asarray(greedy.episode), np.asarray(greedy.step)
    signals: dict[str, np.ndarray] = {}
    ensemble = f"{model.ensemble_type} ensemble std (predict_uncertainty)"
    signals[ensemble] = model.predict_uncertainty(obs)
    signals[f"max per-agent std ({model.ensemble_type})"] = per_agent_std(model, obs)
    if buffer_path is not None:
        visited = buffer_states(buffer_path)
        for key in GridNovelty.KEYS:
            novelty = GridNovelty(n_agents, key)
            novelty.update(visited)
            signals[f"novelty, {key} (replay buffer, {len(visited):,} states)"] = novelty(obs["state"])
    features = lbf_features(obs["state"], step, n_agents)
    rng = np.random.default_rng(seed)
    gate_picks = signals[ensemble] >= np.quantile(signals[ensemble], 1.0 - ask_rate)
    asked = {
        f"advantage model, trained where the {model.ensemble_type} gate asks (top {ask_rate:.0%})": gate_picks,
        f"advantage model, trained on a random {ask_rate:.0%}": rng.random(len(positive)) < ask_rate,
        "advantage model, trained on all states (held-out folds)": np.ones(len(positive), dtype=bool),
    }
    for name, mask in asked.items():
        signals[name] = cross_fit_advantage(features, positive, episode, mask, seed)
    value, gap = greedy_value_and_gap(model, obs)
    signals["reference: low learner value (-Q_tot at the greedy action)"] = -value
    signals["reference: small action gap (-min over agents)"] = -gap
    signals["reference: steps taken in the episode"] = step.astype(np.float64)
    rows = {
        name: dict(scores(s, positive, episode, step), spearman=float(spearmanr(s, regret).statistic))
        for name, s in signals.items()
    }
    return dict(
        model=str(model_path),
        ensemble_type=model.ensemble_type,
        num_timesteps=int(model.num_timesteps),
        n_states=int(len(positive)),
        n_episodes=episodes,
        base_rate=float(positive.mean()),
        mean_regret=float(regret.mean()),
        frac_regret_neg=float((regret < 0).mean()),
        greedy_return=float(np.mean(greedy.returns)),
        expert_arm_return_from_start=float(labels.expert[step == 0].mean()),
        replay_exact=replay_exact,
        expert_steps=expert_steps,
        seconds=time.perf_counter() - start,
        signals=rows,
        arrays=dict(regret=regret, episode=episode, step=step, state=obs["state"], features=features, **signals),
    )


def markdown(result: dict[str, Any]) -> str:
    """The result of :func:`measure` as a markdown table with a header line."""
    lines = [
        f"{result['model']}: {result['num_timesteps']:,} steps, greedy return {result['greedy_return']:.3f} "
        f"over {result['n_episodes']} episodes, {result['n_states']:,} states, regret > 0 in "
        f"{result['base_rate']:.1%} (< 0 in {result['frac_regret_neg']:.1%}), replay exact in "
        f"{result['replay_exact']:.1%}, k = {result['expert_steps']}",
        "",
        "| signal | AUC regret>0 (95% CI, episodes resampled) | AUC, same 10-step stage | top 5% prec. | top 20% prec. |",
        "|---|---|---|---|---|",
    ]
    for name, r in result["signals"].items():
        lo, hi = r["auc_ci"]
        lines.append(
            f"| {name} | {r['auc']:.3f} ({lo:.2f}-{hi:.2f}) | {r['auc_same_stage']:.3f} | {r['top5']:.3f} | {r['top20']:.3f} |"
        )
    lines.append(f"| random (base rate) | 0.500 | 0.500 | {result['base_rate']:.3f} | {result['base_rate']:.3f} |")
    return "\n".join(lines)
