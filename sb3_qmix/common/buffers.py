"""Episode replay buffer for QMIX: whole joint-team episodes, sampled as padded sequences."""

from __future__ import annotations

import warnings
from typing import Any, NamedTuple

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import BaseBuffer, ReplayBuffer
from stable_baselines3.common.vec_env import VecNormalize


class EpisodeBatch(NamedTuple):
    """A minibatch of ``B`` episodes cut to their longest filled length ``T``.

    Observation-like fields have ``T + 1`` steps (the last is the final next observation).
    """

    obs: th.Tensor  # (B, T+1, n_agents, obs_dim)
    state: th.Tensor  # (B, T+1, state_dim)
    action_mask: th.Tensor  # (B, T+1, n_agents, n_actions) bool
    actions: th.Tensor  # (B, T, n_agents) int64
    rewards: th.Tensor  # (B, T)
    terminated: th.Tensor  # (B, T) 1.0 where the episode really ended (not a time limit)
    filled: th.Tensor  # (B, T) 1.0 on the steps to learn from, 0.0 on padding and burn-in steps
    expert: th.Tensor  # (B, T) 1.0 where an expert chose the joint action
    labels: th.Tensor  # (B, T, n_agents) int64 the expert's joint action where known (acted or advised), else -1
    indices: np.ndarray  # (B,) buffer slots sampled
    bootstrap: th.Tensor | None = None  # (B, K) per-episode weights of K ensemble members (None: no ensemble)
    ties: th.Tensor | None = None  # (B, T, n_agents, n_actions) bool actions as good as the label (none: all False)


class EpisodeReplayBuffer(ReplayBuffer):
    """Replay buffer of whole episodes, one slot per episode, written step by step per env.

    It subclasses SB3's ``ReplayBuffer`` (so ``save_replay_buffer`` / ``load_replay_buffer`` work)
    but stores ``(episode, step)`` arrays instead of flat transitions, because recurrent agents
    must be unrolled over whole episodes and feed-forward ones train on the same batches.
    Only finished slots are sampled. Episodes longer than ``max_episode_length`` continue in a
    fresh slot: a long episode is stored as fixed-length windows, whose last step bootstraps from
    the next one's first observation. A recurrent agent unrolls each window from a zero hidden
    state; with ``burn_in > 0`` a continuation window starts with the previous window's last
    ``burn_in`` steps, which only warm the hidden state up (``filled`` is 0 there: no loss), as in
    R2D2's burn-in (Kapturowski et al. 2019) without its stored hidden states.

    Demonstrations (DQfD, Hester et al. 2018): a slot is a *demonstration* when at least
    ``demo_threshold`` of its steps were chosen by the expert. Episodes the expert played
    (warm-up) and the windows of an expert-played prefix (jump start) are demonstrations; an
    episode of the learner's with some expert steps from an uncertainty gate (20% of its steps,
    say) is not. ``expert_batch_share`` and ``protected_fraction`` act on demonstrations only.

    :param buffer_size: capacity in transitions (SB3's unit); it holds
        ``buffer_size // max_episode_length`` episodes.
    :param observation_space: the adapter's Dict observation space.
    :param action_space: the adapter's ``MultiDiscrete`` action space.
    :param device: where sampled tensors go.
    :param n_envs: number of envs writing into the buffer.
    :param max_episode_length: steps learnt from per slot (the window length of long episodes).
    :param optimize_memory_usage: accepted because SB3's ``OffPolicyAlgorithm`` passes it, and has no
        effect: each step's observation is stored once already (the next observation of step ``t`` is
        the observation of step ``t + 1``), which is what SB3's option achieves. ``True`` warns.
    :param handle_timeout_termination: treat ``TimeLimit.truncated`` as a cut, not an end (bootstrap).
    :param n_bootstrap: number of ensemble members that each get a ``Poisson(1)`` weight per stored
        episode, drawn once when the episode's slot is opened (0: none). Fixed per episode, as
        Bootstrapped DQN fixes its masks, so each member trains on its own resample of the data.
    :param bootstrap_seed: seed of those draws; they use their own generator, so an ensemble does not
        change the episodes the main update samples.
    :param burn_in: steps of the previous window replayed (without loss) at the start of a
        continuation window, for recurrent agents (0: none); below ``max_episode_length``.
    :param demo_threshold: share of a slot's steps the expert must have chosen for the slot to be a
        demonstration, in ``(0, 1]``.
    """

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Dict,
        action_space: spaces.MultiDiscrete,
        device: th.device | str = "auto",
        n_envs: int = 1,
        max_episode_length: int = 25,
        optimize_memory_usage: bool = False,
        handle_timeout_termination: bool = True,
        n_bootstrap: int = 0,
        bootstrap_seed: int | None = None,
        burn_in: int = 0,
        demo_threshold: float = 0.5,
    ) -> None:
        BaseBuffer.__init__(self, buffer_size, observation_space, action_space, device, n_envs=n_envs)
        if optimize_memory_usage:
            warnings.warn(
                "EpisodeReplayBuffer ignores optimize_memory_usage=True: it already stores each observation once. "
                "Fix: drop the option.",
                stacklevel=2,
            )
        if max_episode_length < 1:
            raise ValueError(f"max_episode_length must be >= 1, got {max_episode_length}.")
        if int(burn_in) != burn_in or not 0 <= burn_in < max_episode_length:
            raise ValueError(
                f"burn_in must be an integer in [0, max_episode_length) = [0, {max_episode_length}), got {burn_in}. "
                "Fix: a burn-in shorter than the window, e.g. a quarter of it."
            )
        self.max_episode_length = int(max_episode_length)
        self.burn_in = int(burn_in)
        self.set_demo_threshold(demo_threshold)
        self.n_episodes = max(buffer_size // self.max_episode_length, 1)
        self.handle_timeout_termination = handle_timeout_termination
        n_agents, obs_dim = observation_space["obs"].shape
        n_actions = observation_space["action_mask"].shape[1]
        state_dim = observation_space["state"].shape[0]
        E, L = self.n_episodes, self.max_episode_length + self.burn_in  # slot steps: burn-in, then the window
        self.obs = np.zeros((E, L + 1, n_agents, obs_dim), dtype=np.float32)
        self.state = np.zeros((E, L + 1, state_dim), dtype=np.float32)
        self.action_mask = np.zeros((E, L + 1, n_agents, n_actions), dtype=bool)
        self.actions = np.zeros((E, L, n_agents), dtype=np.int64)
        self.rewards = np.zeros((E, L), dtype=np.float32)
        self.terminated = np.zeros((E, L), dtype=np.float32)
        self.expert = np.zeros((E, L), dtype=np.float32)
        self.labels = np.full((E, L, n_agents), -1, dtype=np.int64)
        self.ties = np.zeros((E, L, n_agents, n_actions), dtype=bool)  # the expert's equally good actions, if it told
        self.any_ties = False  # whether any were ever written: samples skip copying an all-False array
        self.lengths = np.zeros(E, dtype=np.int64)  # steps written per slot (burn-in included)
        self.burn = np.zeros(E, dtype=np.int64)  # leading burn-in steps per slot (not learnt from)
        self.expert_steps = np.zeros(E, dtype=np.int64)  # expert-chosen steps per slot (burn-in excluded)
        if n_bootstrap < 0:
            raise ValueError(f"n_bootstrap must be >= 0, got {n_bootstrap}.")
        self.n_bootstrap = int(n_bootstrap)
        self.bootstrap = np.ones((E, n_bootstrap), dtype=np.float32) if n_bootstrap else None
        self._bootstrap_rng = np.random.default_rng(bootstrap_seed)
        # Demonstration handling (DQfD): a share of every minibatch's transitions from demonstrations, and
        # demonstration slots kept from being overwritten while they hold at most protected_fraction of the buffer.
        self.expert_batch_share = 0.0  # (ExpertExplorationCallback's argument of the same name sets it)
        self.protected_fraction = 0.0
        self.complete = np.zeros(E, dtype=bool)  # only finished slots are sampled
        self._slot = np.full(n_envs, -1, dtype=np.int64)  # slot each env writes into (-1: none yet)
        self._step = np.zeros(n_envs, dtype=np.int64)
        self._n_transitions = 0
        #: slots (episodes or windows) finished since the buffer was built: never decreases, so a learner
        #: can count the sequences stored between two of its rollouts (QMIX's updates follow it)
        self.n_sequences_stored = 0
        # Set by the expert hook before `add`: which envs' actions came from an expert, and the expert's
        # advice (its joint action, -1 where none) for envs the agents acted in, and the actions it rates as
        # good as its own ((n_envs, n_agents, n_actions) bool, all False where it did not say).
        self.pending_expert: np.ndarray | None = None
        self.pending_labels: np.ndarray | None = None
        self.pending_ties: np.ndarray | None = None

    def __setstate__(self, state: dict[str, Any]) -> None:
        # Buffers pickled by earlier versions: derive what they did not store.
        self.__dict__.update(state)
        if "has_expert" not in state and "expert_steps" not in state:  # before demonstrations were tracked
            self.expert_batch_share, self.protected_fraction = 0.0, 0.0
        if "expert_share" in self.__dict__:  # the setting's old name
            self.expert_batch_share = self.__dict__.pop("expert_share")
        self.__dict__.pop("has_expert", None)  # (any expert step: replaced by the share rule)
        if "labels" not in state:
            self.labels = np.where(self.expert[..., None] > 0, self.actions, -1)
            self.pending_labels = None
        if "ties" not in state:
            self.ties = np.zeros((*self.labels.shape, self.action_mask.shape[-1]), dtype=bool)
            self.pending_ties = None
        self.__dict__.setdefault("any_ties", bool(self.ties.any()))
        if "expert_steps" not in state:
            self.expert_steps = self.expert.sum(axis=1).astype(np.int64)
            self.burn = np.zeros(self.n_episodes, dtype=np.int64)
            self.burn_in, self.demo_threshold = 0, 0.5
        self.__dict__.setdefault("n_sequences_stored", int(self.complete.sum()))

    def set_demo_threshold(self, value: float) -> None:
        """Set the share of expert steps that makes a slot a demonstration (see the class docstring).

        :param value: in ``(0, 1]``.
        """
        if not 0.0 < value <= 1.0:
            raise ValueError(
                f"demo_threshold must be in (0, 1], got {value}. Fix: e.g. 0.5 (a slot is a demonstration when the "
                "expert chose at least half of its steps)."
            )
        self.demo_threshold = float(value)

    def is_demo(self) -> np.ndarray:
        """:return: ``(n_slots,)`` True for finished slots that are demonstrations."""
        learnt = self.lengths - self.burn
        return self.complete & (learnt > 0) & (self.expert_steps >= self.demo_threshold * learnt - 1e-9)

    def discard_pending(self) -> None:
        """Forget the expert flags and advice set for a step that will not be stored (the envs reset)."""
        self.pending_expert, self.pending_labels, self.pending_ties = None, None, None

    # ----------------------------------------------------------------- writing
    def _advance(self) -> int:
        slot = self.pos
        self.pos = (self.pos + 1) % self.n_episodes
        if self.pos == 0:
            self.full = True
        return slot

    def _next_free_slot(self) -> int:
        """The FIFO slot, stepping over protected expert episodes (at most one lap)."""
        slot = self._advance()
        protected = getattr(self, "protected_fraction", 0.0)
        if protected > 0.0:
            held = self.is_demo()
            cap = protected * self.n_episodes
            for _ in range(self.n_episodes - 1):
                if not held[slot] or held.sum() > cap:
                    break
                slot = self._advance()
        return slot

    def _open_slot(self, env: int) -> int:
        slot = self._next_free_slot()
        if self.complete[slot]:
            self._n_transitions -= int(self.lengths[slot] - self.burn[slot])
        self.complete[slot] = False
        self.lengths[slot] = 0
        self.burn[slot] = 0
        self.expert_steps[slot] = 0
        if self.bootstrap is not None:
            # Poisson(1) counts: the online version of resampling with replacement (Oza & Russell 2001).
            self.bootstrap[slot] = self._bootstrap_rng.poisson(1.0, self.n_bootstrap)
        # The oldest slot may still be written by another env (an episode longer than the buffer
        # turns over): it is taken anyway, and that env restarts in a fresh slot at its next add.
        for other in np.flatnonzero(self._slot == slot):
            self._slot[other] = -1
        self._slot[env] = slot
        self._step[env] = 0
        return slot

    def add(  # type: ignore[override]
        self,
        obs: dict[str, np.ndarray],
        next_obs: dict[str, np.ndarray],
        action: np.ndarray,
        reward: np.ndarray,
        done: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        """Append one vector step: ``obs`` / ``next_obs`` batches with a leading ``n_envs`` axis.

        :param obs: observation the actions were chosen on.
        :param next_obs: next observation (the terminal one where an episode ended).
        :param action: ``(n_envs, n_agents)`` joint actions.
        :param reward: ``(n_envs,)`` team rewards.
        :param done: ``(n_envs,)`` episode ends (termination or truncation).
        :param infos: per-env infos; ``TimeLimit.truncated`` marks time-limit cuts.
        """
        action = np.asarray(action).reshape(self.n_envs, -1)
        expert = self.pending_expert if self.pending_expert is not None else np.zeros(self.n_envs, dtype=bool)
        expert = np.asarray(expert, dtype=bool).reshape(self.n_envs)
        labels = getattr(self, "pending_labels", None)
        labels = np.full(action.shape, -1, dtype=np.int64) if labels is None else np.asarray(labels, dtype=np.int64)
        ties = getattr(self, "pending_ties", None)
        self.discard_pending()
        done = np.asarray(done, dtype=bool).reshape(self.n_envs)
        for env in np.flatnonzero(self._slot < 0):
            self._open_slot(env)
        # All envs write one step each: fancy indexing over (slot, step) pairs, no per-env loop.
        slots, t = self._slot.copy(), self._step.copy()
        starting = np.flatnonzero(t == 0)
        if starting.size:
            self._write_obs(slots[starting], t[starting], obs, starting)
        timeout = np.zeros(self.n_envs, dtype=bool)
        if self.handle_timeout_termination:
            timeout = np.array([bool(info.get("TimeLimit.truncated", False)) for info in infos])
        self.actions[slots, t] = action
        self.rewards[slots, t] = np.asarray(reward).reshape(self.n_envs)
        self.terminated[slots, t] = done & ~timeout
        self.expert[slots, t] = expert
        self.labels[slots, t] = np.where(expert[:, None], action, labels)  # an expert's own action is its label
        self.ties[slots, t] = False if ties is None else ties
        self.any_ties = self.any_ties or (ties is not None and bool(np.any(ties)))
        np.add.at(self.expert_steps, slots, expert.astype(np.int64))
        self._write_obs(slots, t + 1, next_obs, np.arange(self.n_envs))
        self._step = t + 1
        self.lengths[slots] = t + 1
        for env in np.flatnonzero(done | (t + 1 - self.burn[slots] == self.max_episode_length)):
            slot = int(slots[env])
            self.complete[slot] = True
            self._n_transitions += int(t[env] + 1 - self.burn[slot])
            self.n_sequences_stored += 1
            if done[env]:
                self._slot[env] = -1
            else:
                # The episode goes on past the window: continue in a new slot from next_obs.
                self._continue_in_new_slot(env, slot, next_obs)

    def _continue_in_new_slot(self, env: int, previous: int, next_obs: dict[str, np.ndarray]) -> None:
        """Open the next window of ``env``'s episode, its first ``burn_in`` steps copied from ``previous``."""
        end = int(self.lengths[previous])
        new = self._open_slot(env)
        b = min(self.burn_in, end)
        if b:
            steps = slice(end - b, end)
            for name in ("obs", "state", "action_mask", "actions", "rewards", "terminated", "expert", "labels", "ties"):
                getattr(self, name)[new, :b] = getattr(self, name)[previous, steps]
            self.burn[new] = self.lengths[new] = self._step[env] = b
        self._write_obs(np.array([new]), np.array([b]), next_obs, np.array([env]))

    def _write_obs(self, slots: np.ndarray, t: np.ndarray, obs: dict[str, np.ndarray], envs: np.ndarray) -> None:
        self.obs[slots, t] = obs["obs"][envs]
        self.state[slots, t] = obs["state"][envs]
        self.action_mask[slots, t] = obs["action_mask"][envs]

    def end_open_episodes(self) -> None:
        """Close the half-written episode of every env: their next ``add`` opens a new slot.

        Call it whenever the envs are reset while episodes are open (``learn`` does, when SB3 resets
        the envs at its start or after a callback stopped it; a resumed run does, after restoring
        the buffer). Otherwise the next ``add`` would continue the old episode with the new one's
        steps. The steps already stored stay, as an episode cut by a time limit (sampled, and its
        last step bootstraps from its next observation); a slot with no step yet is dropped.
        """
        for env in np.flatnonzero((self._slot >= 0) & (self._step > self.burn[np.maximum(self._slot, 0)])):
            slot = self._slot[env]
            self.complete[slot] = True
            self._n_transitions += int(self.lengths[slot] - self.burn[slot])
            self.n_sequences_stored += 1
        self._slot[:] = -1
        self._step[:] = 0
        self.discard_pending()  # a step chosen before the reset is never stored

    # ----------------------------------------------------------------- reading
    def size(self) -> int:
        """Number of transitions in finished episodes (what can be sampled)."""
        return self._n_transitions

    def n_complete(self) -> int:
        """Number of finished slots (episodes or windows) held."""
        return int(self.complete.sum())

    def n_demos(self) -> int:
        """Number of finished slots that are demonstrations."""
        return int(self.is_demo().sum())

    def sample(self, batch_size: int, env: VecNormalize | None = None) -> EpisodeBatch:  # type: ignore[override]
        """Sample ``batch_size`` finished slots uniformly (with replacement if fewer are held).

        With ``expert_batch_share > 0`` (and both demonstrations and other slots held), demonstrations
        make up ``expert_batch_share`` of the minibatch's transitions in expectation: ``n`` slots are
        drawn from the demonstrations and the rest from the other slots, with ``n`` chosen from the
        two groups' mean lengths (demonstrations are often shorter: an expert finishes sooner).

        :param batch_size: number of slots.
        :param env: unused (VecNormalize is not supported for Dict team observations).
        :return: the padded batch, cut to its longest slot.
        """
        candidates = np.flatnonzero(self.complete)
        if candidates.size == 0:
            raise RuntimeError("The replay buffer holds no finished episode yet. Fix: raise learning_starts.")
        share = getattr(self, "expert_batch_share", 0.0)
        if share > 0.0:
            demo = self.is_demo()
            demos, others = np.flatnonzero(demo), np.flatnonzero(self.complete & ~demo)
            if demos.size and others.size:
                learnt = self.lengths - self.burn
                n_demo = _demo_count(share, batch_size, float(learnt[demos].mean()), float(learnt[others].mean()))
                parts = [
                    np.random.choice(demos, size=n_demo, replace=demos.size < n_demo),
                    np.random.choice(others, size=batch_size - n_demo, replace=others.size < batch_size - n_demo),
                ]
                return self._get_samples(np.concatenate(parts))
        return self._get_samples(np.random.choice(candidates, size=batch_size, replace=candidates.size < batch_size))

    def _get_samples(self, batch_inds: np.ndarray, env: VecNormalize | None = None) -> EpisodeBatch:  # type: ignore[override]
        T = int(self.lengths[batch_inds].max())
        steps = np.arange(T)[None, :]
        filled = ((steps < self.lengths[batch_inds][:, None]) & (steps >= self.burn[batch_inds][:, None])).astype(np.float32)
        to = self.to_torch
        return EpisodeBatch(
            obs=to(self.obs[batch_inds, : T + 1]),
            state=to(self.state[batch_inds, : T + 1]),
            action_mask=th.as_tensor(self.action_mask[batch_inds, : T + 1], device=self.device),
            actions=th.as_tensor(self.actions[batch_inds, :T], device=self.device),
            rewards=to(self.rewards[batch_inds, :T]),
            terminated=to(self.terminated[batch_inds, :T]),
            filled=to(filled),
            expert=to(self.expert[batch_inds, :T]),
            labels=th.as_tensor(self.labels[batch_inds, :T], device=self.device),
            indices=batch_inds,
            bootstrap=to(self.bootstrap[batch_inds]) if getattr(self, "bootstrap", None) is not None else None,
            ties=th.as_tensor(self.ties[batch_inds, :T], device=self.device) if self.any_ties else None,
        )

    def reset(self) -> None:
        """Empty the buffer."""
        super().reset()
        self.complete[:] = False
        self.lengths[:] = 0
        self.burn[:] = 0
        self.expert_steps[:] = 0
        self.ties[:] = False
        self.any_ties = False
        self._slot[:] = -1
        self._step[:] = 0
        self._n_transitions = 0


def _demo_count(share: float, batch_size: int, demo_length: float, other_length: float) -> int:
    """Demonstration slots in a minibatch of ``batch_size`` so that their transitions make up ``share`` of it.

    Solves ``n * Ld / (n * Ld + (B - n) * Lo) = share`` for ``n`` (rounded, within ``[0, B]``).
    """
    n = share * batch_size * other_length / max(share * other_length + (1.0 - share) * demo_length, 1e-9)
    return int(min(max(round(n), 0), batch_size))
