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
    filled: th.Tensor  # (B, T) 1.0 on real steps, 0.0 on padding
    expert: th.Tensor  # (B, T) 1.0 where an expert chose the joint action
    labels: th.Tensor  # (B, T, n_agents) int64 the expert's joint action where known (acted or advised), else -1
    indices: np.ndarray  # (B,) buffer slots sampled
    bootstrap: th.Tensor | None = None  # (B, K) per-episode weights of K ensemble members (None: no ensemble)


class EpisodeReplayBuffer(ReplayBuffer):
    """Replay buffer of whole episodes, one slot per episode, written step by step per env.

    It subclasses SB3's ``ReplayBuffer`` (so ``save_replay_buffer`` / ``load_replay_buffer`` work)
    but stores ``(episode, step)`` arrays instead of flat transitions, because recurrent agents
    must be unrolled over whole episodes and feed-forward ones train on the same batches.
    Only finished episodes are sampled. Episodes longer than ``max_episode_length`` continue
    in a fresh slot (the recurrent state then restarts there, as in a truncated BPTT).

    :param buffer_size: capacity in transitions (SB3's unit); it holds
        ``buffer_size // max_episode_length`` episodes.
    :param observation_space: the adapter's Dict observation space.
    :param action_space: the adapter's ``MultiDiscrete`` action space.
    :param device: where sampled tensors go.
    :param n_envs: number of envs writing into the buffer.
    :param max_episode_length: steps per slot.
    :param optimize_memory_usage: accepted because SB3's ``OffPolicyAlgorithm`` passes it, and has no
        effect: each step's observation is stored once already (the next observation of step ``t`` is
        the observation of step ``t + 1``), which is what SB3's option achieves. ``True`` warns.
    :param handle_timeout_termination: treat ``TimeLimit.truncated`` as a cut, not an end (bootstrap).
    :param n_bootstrap: number of ensemble members that each get a ``Poisson(1)`` weight per stored
        episode, drawn once when the episode's slot is opened (0: none). Fixed per episode, as
        Bootstrapped DQN fixes its masks, so each member trains on its own resample of the data.
    :param bootstrap_seed: seed of those draws; they use their own generator, so an ensemble does not
        change the episodes the main update samples.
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
        self.max_episode_length = int(max_episode_length)
        self.n_episodes = max(buffer_size // self.max_episode_length, 1)
        self.handle_timeout_termination = handle_timeout_termination
        n_agents, obs_dim = observation_space["obs"].shape
        n_actions = observation_space["action_mask"].shape[1]
        state_dim = observation_space["state"].shape[0]
        E, L = self.n_episodes, self.max_episode_length
        self.obs = np.zeros((E, L + 1, n_agents, obs_dim), dtype=np.float32)
        self.state = np.zeros((E, L + 1, state_dim), dtype=np.float32)
        self.action_mask = np.zeros((E, L + 1, n_agents, n_actions), dtype=bool)
        self.actions = np.zeros((E, L, n_agents), dtype=np.int64)
        self.rewards = np.zeros((E, L), dtype=np.float32)
        self.terminated = np.zeros((E, L), dtype=np.float32)
        self.expert = np.zeros((E, L), dtype=np.float32)
        self.labels = np.full((E, L, n_agents), -1, dtype=np.int64)
        self.lengths = np.zeros(E, dtype=np.int64)  # filled steps per slot
        if n_bootstrap < 0:
            raise ValueError(f"n_bootstrap must be >= 0, got {n_bootstrap}.")
        self.n_bootstrap = int(n_bootstrap)
        self.bootstrap = np.ones((E, n_bootstrap), dtype=np.float32) if n_bootstrap else None
        self._bootstrap_rng = np.random.default_rng(bootstrap_seed)
        self.has_expert = np.zeros(E, dtype=bool)  # the slot's episode holds an expert step
        # Demonstration handling (DQfD): a share of every minibatch from expert episodes, and slots of
        # expert episodes kept from being overwritten while they hold at most protected_fraction of the buffer.
        self.expert_share = 0.0
        self.protected_fraction = 0.0
        self.complete = np.zeros(E, dtype=bool)  # only finished slots are sampled
        self._slot = np.full(n_envs, -1, dtype=np.int64)  # slot each env writes into (-1: none yet)
        self._step = np.zeros(n_envs, dtype=np.int64)
        self._n_transitions = 0
        # Set by the expert hook before `add`: which envs' actions came from an expert, and the expert's
        # advice (its joint action, -1 where none) for envs the agents acted in.
        self.pending_expert: np.ndarray | None = None
        self.pending_labels: np.ndarray | None = None

    def __setstate__(self, state: dict[str, Any]) -> None:
        # Buffers pickled before demonstrations were tracked: no expert slot known, no share, no protection.
        self.__dict__.update(state)
        if "has_expert" not in state:
            self.has_expert = self.expert.any(axis=1) & self.complete
            self.expert_share, self.protected_fraction = 0.0, 0.0
        if "labels" not in state:
            self.labels = np.where(self.expert[..., None] > 0, self.actions, -1)
            self.pending_labels = None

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
            held = self.complete & self.has_expert
            cap = protected * self.n_episodes
            for _ in range(self.n_episodes - 1):
                if not held[slot] or held.sum() > cap:
                    break
                slot = self._advance()
        return slot

    def _open_slot(self, env: int) -> int:
        slot = self._next_free_slot()
        self.has_expert[slot] = False
        if self.complete[slot]:
            self._n_transitions -= int(self.lengths[slot])
        self.complete[slot] = False
        self.lengths[slot] = 0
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
        labels = getattr(self, "pending_labels", None)
        labels = np.full(action.shape, -1, dtype=np.int64) if labels is None else np.asarray(labels, dtype=np.int64)
        self.pending_expert, self.pending_labels = None, None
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
        self.has_expert[slots[expert]] = True
        self._write_obs(slots, t + 1, next_obs, np.arange(self.n_envs))
        self._step = t + 1
        self.lengths[slots] = t + 1
        for env in np.flatnonzero(done | (t + 1 == self.max_episode_length)):
            self.complete[slots[env]] = True
            self._n_transitions += int(t[env] + 1)
            if done[env]:
                self._slot[env] = -1
            else:
                # Episode goes on past the slot length: continue in a new slot from next_obs.
                new_slot = self._open_slot(env)
                self._write_obs(np.array([new_slot]), np.array([0]), next_obs, np.array([env]))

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
        for env in np.flatnonzero((self._slot >= 0) & (self._step > 0)):
            slot = self._slot[env]
            self.complete[slot] = True
            self._n_transitions += int(self.lengths[slot])
        self._slot[:] = -1
        self._step[:] = 0

    # ----------------------------------------------------------------- reading
    def size(self) -> int:
        """Number of transitions in finished episodes (what can be sampled)."""
        return self._n_transitions

    def n_complete(self) -> int:
        """Number of finished episodes held."""
        return int(self.complete.sum())

    def sample(self, batch_size: int, env: VecNormalize | None = None) -> EpisodeBatch:  # type: ignore[override]
        """Sample ``batch_size`` finished episodes uniformly (with replacement if fewer are held).

        With ``expert_share > 0``, ``round(expert_share * batch_size)`` of them are drawn from the
        finished episodes that hold expert steps (while there are any), the rest from all.

        :param batch_size: number of episodes.
        :param env: unused (VecNormalize is not supported for Dict team observations).
        :return: the padded batch, cut to its longest episode.
        """
        candidates = np.flatnonzero(self.complete)
        if candidates.size == 0:
            raise RuntimeError("The replay buffer holds no finished episode yet. Fix: raise learning_starts.")
        n_expert = 0
        if getattr(self, "expert_share", 0.0) > 0.0:
            demos = np.flatnonzero(self.complete & self.has_expert)
            if demos.size:
                n_expert = int(round(self.expert_share * batch_size))
        parts = []
        if n_expert:
            parts.append(np.random.choice(demos, size=n_expert, replace=demos.size < n_expert))
        rest = batch_size - n_expert
        parts.append(np.random.choice(candidates, size=rest, replace=candidates.size < rest))
        return self._get_samples(np.concatenate(parts))

    def _get_samples(self, batch_inds: np.ndarray, env: VecNormalize | None = None) -> EpisodeBatch:  # type: ignore[override]
        T = int(self.lengths[batch_inds].max())
        filled = (np.arange(T)[None, :] < self.lengths[batch_inds][:, None]).astype(np.float32)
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
        )

    def reset(self) -> None:
        """Empty the buffer."""
        super().reset()
        self.complete[:] = False
        self.has_expert[:] = False
        self.lengths[:] = 0
        self._slot[:] = -1
        self._step[:] = 0
        self._n_transitions = 0
