"""The regret of not asking the expert: the label a gate signal is scored against.

From an exact copy of one env's state (``copy.deepcopy`` of the single-env adapter, the random
generator of the wrapped env included), the expert drives ``k`` steps and then the learner, to the
episode's end; against the learner alone from another copy. The regret is the difference of the two
(undiscounted) returns: positive where handing the state to the expert pays.

Policies are anything with SB3's ``predict(observation, deterministic=True)`` on the adapter's
batched Dict observation (:class:`~sb3_qmix.QMIX`, the planners). The copies of many states step
in lockstep, so the learner acts on one batch per step.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np


class Policy(Protocol):
    """SB3's ``predict`` on a batched Dict observation."""

    def predict(self, observation: dict[str, np.ndarray], deterministic: bool = True) -> tuple[np.ndarray, Any]: ...


def stack(observations: Sequence[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Batch single-env Dict observations along a new first axis."""
    return {key: np.stack([o[key] for o in observations]) for key in observations[0]}


def rollout_returns(
    envs: Sequence[Any],
    observations: Sequence[dict[str, np.ndarray]],
    learner: Policy,
    expert: Policy | None = None,
    expert_steps: int = 0,
    max_steps: int = 10_000,
) -> np.ndarray:
    """Return from each env's current state to its episode's end: ``expert`` for ``expert_steps`` steps, then ``learner``.

    The envs are stepped as they are (pass copies to keep the originals).

    :param envs: single gymnasium envs (e.g. :class:`~sb3_qmix.envs.ParallelEnvAdapter`) mid-episode.
    :param observations: each env's current observation.
    :param learner: the policy after the expert's steps (deterministic).
    :param expert: the policy of the first ``expert_steps`` steps (``None``: the learner throughout).
    :param expert_steps: steps the expert drives.
    :param max_steps: a bound on the steps to an episode's end.
    :return: ``(len(envs),)`` undiscounted returns.
    """
    if expert_steps and expert is None:
        raise ValueError("expert_steps > 0 needs an expert. Fix: pass expert= or expert_steps=0.")
    n = len(envs)
    total = np.zeros(n)
    live = np.ones(n, dtype=bool)
    obs = list(observations)
    for t in range(max_steps):
        idx = np.flatnonzero(live).tolist()
        if not idx:
            return total
        policy = expert if (expert is not None and t < expert_steps) else learner
        actions, _ = policy.predict(stack([obs[i] for i in idx]), deterministic=True)
        for j, i in enumerate(idx):
            obs[i], reward, terminated, truncated, _ = envs[i].step(actions[j])
            total[i] += float(reward)
            if terminated or truncated:
                live[i] = False
    raise RuntimeError(f"an episode ran past max_steps={max_steps}. Fix: raise max_steps or give the env a time limit.")


@dataclass
class GreedyStates:
    """The states of the learner's greedy episodes, each with a copy of the env to restart from.

    :param envs: ``deepcopy`` of the env at each state (before the step from it).
    :param observations: the observation at each state.
    :param episode: the episode index of each state.
    :param step: steps taken in the episode before each state.
    :param to_go: the learner's return from each state to the episode's end, as it was played.
    :param returns: each episode's return.
    """

    envs: list[Any] = field(default_factory=list)
    observations: list[dict[str, np.ndarray]] = field(default_factory=list)
    episode: list[int] = field(default_factory=list)
    step: list[int] = field(default_factory=list)
    to_go: list[float] = field(default_factory=list)
    returns: list[float] = field(default_factory=list)


def collect_greedy_states(env: Any, learner: Policy, n_episodes: int, seed: int = 0) -> GreedyStates:
    """Play ``n_episodes`` greedy episodes of ``learner`` on ``env`` (reset with ``seed + e``), keeping every state.

    :param env: a single gymnasium env (the adapter); it is stepped, not copied.
    :param learner: the policy.
    :param n_episodes: episodes to play.
    :param seed: seed of the first reset.
    :return: the states, with a deep copy of the env at each.
    """
    out = GreedyStates()
    for e in range(n_episodes):
        obs, _ = env.reset(seed=seed + e)
        rewards: list[float] = []
        done = False
        while not done:
            out.envs.append(copy.deepcopy(env))
            out.observations.append(obs)
            out.episode.append(e)
            out.step.append(len(rewards))
            actions, _ = learner.predict(stack([obs]), deterministic=True)
            obs, reward, terminated, truncated, _ = env.step(actions[0])
            rewards.append(float(reward))
            done = terminated or truncated
        out.to_go += list(np.cumsum(rewards[::-1])[::-1])
        out.returns.append(float(sum(rewards)))
    return out


@dataclass
class Regret:
    """Regret labels of states.

    :param expert: return when the expert drives the first ``expert_steps`` steps, then the learner.
    :param learner: return of the learner alone.
    """

    expert: np.ndarray
    learner: np.ndarray

    @property
    def regret(self) -> np.ndarray:
        """``expert - learner``: positive where the expert pays."""
        return self.expert - self.learner


def regret_labels(
    envs: Sequence[Any],
    observations: Sequence[dict[str, np.ndarray]],
    learner: Policy,
    expert: Policy,
    expert_steps: int = 5,
) -> Regret:
    """Regret of each state: the expert for ``expert_steps`` steps then the learner, against the learner alone.

    Each arm plays from its own ``deepcopy`` of the env, so ``envs`` are left as they are.

    :param envs: single envs at the states (e.g. :attr:`GreedyStates.envs`).
    :param observations: their observations.
    :param learner: the learner (deterministic).
    :param expert: the expert (deterministic).
    :param expert_steps: ``k``, steps the expert drives (>= 1).
    :return: both arms' returns.
    """
    if expert_steps < 1:
        raise ValueError(f"expert_steps must be >= 1, got {expert_steps}.")
    with_expert = rollout_returns([copy.deepcopy(e) for e in envs], observations, learner, expert, expert_steps)
    alone = rollout_returns([copy.deepcopy(e) for e in envs], observations, learner)
    return Regret(expert=with_expert, learner=alone)
