"""A batched numpy re-implementation of mpe2's ``simple_spread_v3`` as an SB3 ``VecEnv``.

Steps ``n_envs`` worlds at once with array operations and exposes exactly the spaces, rewards
and episode ends of ``DummyVecEnv([ParallelEnvAdapter(simple_spread_v3.parallel_env(...))])``
with discrete actions, without the per-agent, per-env Python overhead of PettingZoo's AEC loop.

Physics, rewards, observations and the initial-state distribution follow
``mpe2/_mpe_utils/core.py``, ``mpe2/_mpe_utils/simple_env.py`` and
``mpe2/simple_spread/simple_spread.py`` (mpe2 1.1.1), with curriculum, partial observability and
``terminate_on_success`` at their defaults (off).
"""

from __future__ import annotations

import numbers
from collections.abc import Sequence
from typing import Any

import numpy as np
from gymnasium import spaces

from sb3_qmix.envs.batched_vec_env import BatchedVecEnv, DictObs, DictStepReturn, is_int

__all__ = ["VecSimpleSpread"]

# World constants of mpe2 (core.World, simple_spread.Scenario, SimpleEnv._set_action).
_DT = 0.1
_DAMPING = 0.25
_CONTACT_FORCE = 1e2
_CONTACT_MARGIN = 1e-3
_AGENT_SIZE = 0.15
_AGENT_MASS = 1.0
_SENSITIVITY = 5.0  # agent.accel is None in simple_spread, so mpe2 uses 5.0
_N_ACTIONS = 5  # movable, silent agents: dim_p * 2 + 1
_DIM_C = 2  # world.dim_c; agents are silent so their comm state is always zeros

# Discrete action -> physical force, already scaled by sensitivity.
# 0 no-op, 1 left (-x), 2 right (+x), 3 down (-y), 4 up (+y).
_ACTION_FORCE = _SENSITIVITY * np.array([[0.0, 0.0], [-1.0, 0.0], [1.0, 0.0], [0.0, -1.0], [0.0, 1.0]])


def _is_real(value: Any) -> bool:
    # Through Any: typeshed does not register float as numbers.Real, so an inline isinstance
    # would make mypy treat the rest of __init__ as unreachable.
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


class VecSimpleSpread(BatchedVecEnv):
    """``n_envs`` copies of mpe2 ``simple_spread_v3`` (discrete actions) stepped as one batch.

    Spaces (identical to ``ParallelEnvAdapter`` around
    ``simple_spread_v3.parallel_env(N=N, local_ratio=..., max_cycles=..., continuous_actions=False)``),
    with ``obs_dim = 6 * N``:

    - observation: ``Dict(obs=Box((N, obs_dim)), state=Box((N * obs_dim,)), action_mask=MultiBinary((N, 5)))``;
      ``obs[i]`` is agent ``i``'s mpe2 observation
      ``[self_vel, self_pos, landmark_rel_pos * N, other_agent_rel_pos * (N - 1), comm * (N - 1)]``,
      ``state`` is mpe2's ``env.state()`` (all observations concatenated), the mask is all ones.
    - action: ``MultiDiscrete([5] * N)``.
    - reward: the ``"sum"`` (or ``"mean"``) over agents of mpe2's per-agent rewards
      ``(1 - local_ratio) * global + local_ratio * local``.

    Episodes always end by truncation after exactly ``max_cycles`` steps; finished worlds are
    reset automatically, with ``info["terminal_observation"]`` (a dict without batch axis) and
    ``info["TimeLimit.truncated"] = True``, as ``DummyVecEnv`` does.

    Seeding: every world owns a ``numpy.random.Generator`` created with
    ``gymnasium.utils.seeding.np_random`` and draws its initial state in the same order as mpe2,
    so world ``i`` seeded with ``s + i`` (``seed=s`` in the constructor, or :meth:`seed` before
    :meth:`reset`) replays the initial states of ``simple_spread_v3.parallel_env().reset(seed=s + i)``
    followed by unseeded resets.

    State is kept in float64, as in mpe2; observations are cast to float32 at the end, like
    mpe2's ``observe``.

    :param n_envs: number of worlds.
    :param N: number of agents (and landmarks) per world.
    :param local_ratio: weight of the local (collision) reward; the global reward gets ``1 - local_ratio``.
    :param max_cycles: episode length in steps (truncation).
    :param reward_aggregation: ``"sum"`` or ``"mean"`` of the agents' rewards.
    :param seed: seed of world 0 (world ``i`` gets ``seed + i``); ``None`` for random seeds.
    """

    actions_fix = "pass discrete actions 0 (no-op), 1 (left), 2 (right), 3 (down), 4 (up)."
    agents_name = "N"
    render_fix = (
        "use DummyVecEnv([ParallelEnvAdapter(simple_spread_v3.parallel_env(render_mode='rgb_array'))]) to look at episodes."
    )

    def __init__(
        self,
        n_envs: int = 8,
        N: int = 3,
        local_ratio: float = 0.5,
        max_cycles: int = 25,
        reward_aggregation: str = "sum",
        seed: int | None = None,
    ) -> None:
        self._check_n_envs(n_envs)
        if not is_int(N) or N < 1:
            raise ValueError(f"N (number of agents and landmarks) must be a positive integer, got {N!r}. Fix: pass e.g. N=3.")
        if not _is_real(local_ratio) or not 0.0 <= float(local_ratio) <= 1.0:
            raise ValueError(
                f"local_ratio must be a number in [0, 1] (the weight of the local reward), got {local_ratio!r}. "
                "Fix: pass e.g. local_ratio=0.5."
            )
        if not is_int(max_cycles) or max_cycles < 1:
            raise ValueError(
                f"max_cycles must be a positive integer (steps per episode), got {max_cycles!r}. Fix: pass e.g. max_cycles=25."
            )
        self._check_reward_aggregation(reward_aggregation)
        self._check_seed(seed)

        n_envs, N = int(n_envs), int(N)
        self.N = N
        self.n_agents = N
        self.n_actions = _N_ACTIONS
        self.local_ratio = float(local_ratio)
        self.max_cycles = int(max_cycles)
        self.max_episode_length = self.max_cycles  # read by QMIX to size its episode buffer
        self.reward_aggregation = reward_aggregation
        self.possible_agents = [f"agent_{i}" for i in range(N)]
        # [vel 2, pos 2, landmarks 2N, other agents 2(N-1), comm 2(N-1)]
        self.obs_dim = 4 + 2 * N + 2 * (N - 1) + _DIM_C * (N - 1)
        n_others = N - 1
        # Same layout as sb3_qmix.envs.entities registers for simple_spread_v3 (kept local so
        # this module imports standalone).
        layout: list[tuple[str, int, int]] = [("self", 1, 4), ("landmark", N, 2)]
        if n_others:
            layout += [("agent", n_others, 2), ("comm", n_others, _DIM_C)]
        self.entity_layout = tuple(layout)

        observation_space = self._agents_observation_space(self.obs_dim, N * self.obs_dim)
        action_space = spaces.MultiDiscrete([_N_ACTIONS] * N)
        super().__init__(n_envs, observation_space, action_space, seed)
        # VecEnv.__init__ replaces `metadata`; the name lets planners find their task adapter (get_task).
        self.metadata = {**self.metadata, "name": "simple_spread_v3"}

        E = n_envs
        # World state (float64 like mpe2).
        self._agent_pos = np.zeros((E, N, 2))
        self._agent_vel = np.zeros((E, N, 2))
        self._landmark_pos = np.zeros((E, N, 2))
        self._steps = np.zeros(E, dtype=np.int64)

        # Pairwise agent geometry of the current positions; computed once per step by
        # _observe() and reused for the next step's contact forces.
        self._delta = np.zeros((E, N, N, 2))  # pos_i - pos_j
        self._dist = np.zeros((E, N, N))  # |pos_i - pos_j|, inf on the diagonal (no self-contact)
        # Scratch buffers, so step() allocates only what it returns.
        self._force = np.zeros((E, N, 2))
        self._contact = np.zeros((E, N, N, 2))
        self._pen = np.zeros((E, N, N))
        self._sq = np.zeros((E, N, N, 2))
        self._lm_rel = np.zeros((E, N, N, 2))  # landmark_l - pos_i, [e, i, l]
        self._lm_sq = np.zeros((E, N, N, 2))
        self._lm_dist = np.zeros((E, N, N))
        self._tmp2 = np.zeros((E, N, 2))
        self._rew_agent = np.zeros((E, N))
        self._collide = np.zeros((E, N, N), dtype=bool)
        # Flat (i * N + j) indices of the pairs j != i, in mpe2's "others" order.
        self._other_idx = np.array([i * N + j for i in range(N) for j in range(N) if j != i], dtype=np.intp)
        self._diag = np.arange(N)
        self._mask = np.ones((E, N, _N_ACTIONS), dtype=np.int8)
        # Layout offsets inside one observation row.
        self._lm_slice = slice(4, 4 + 2 * N)
        self._other_slice = slice(4 + 2 * N, 4 + 2 * N + 2 * n_others)

    # ------------------------------------------------------------------ simulation
    def _reset_worlds(self, env_indices: Sequence[int] | np.ndarray) -> None:
        """Draw fresh initial states for some worlds, in mpe2's ``reset_world`` order.

        :param env_indices: worlds to reset.
        """
        N = self.N
        for e in env_indices:
            # mpe2 draws uniform(-1, 1, 2) per agent, then per landmark: the same stream as one
            # (2N, 2) draw. Landmarks are not scaled.
            draw = self._rngs[e].uniform(-1, +1, (2 * N, 2))
            self._agent_pos[e] = draw[:N]
            self._landmark_pos[e] = draw[N:]
        self._agent_vel[env_indices] = 0.0
        self._steps[env_indices] = 0

    def _pairwise(self) -> None:
        """Recompute the agent-pair geometry (``_delta``, ``_dist``) from current positions."""
        pos = self._agent_pos
        np.subtract(pos[:, :, None, :], pos[:, None, :, :], out=self._delta)
        np.square(self._delta, out=self._sq)
        # sqrt(dx^2 + dy^2): the same float ops as mpe2's sqrt(sum(square(delta))).
        np.add(self._sq[..., 0], self._sq[..., 1], out=self._dist)
        np.sqrt(self._dist, out=self._dist)
        # inf on the diagonal: zero contact force (0 / inf, logaddexp(0, -inf) = 0), no self-collision.
        self._dist[:, self._diag, self._diag] = np.inf

    def _observe(self) -> DictObs:
        """Refresh the pair geometry and build a fresh batch of observations.

        :return: ``{"obs": (E, N, obs_dim), "state": (E, N * obs_dim), "action_mask": (E, N, 5)}``.
        """
        E, N = self.num_envs, self.N
        self._pairwise()
        np.subtract(self._landmark_pos[:, None, :, :], self._agent_pos[:, :, None, :], out=self._lm_rel)
        obs = np.empty((E, N, self.obs_dim), dtype=np.float32)
        obs[:, :, 0:2] = self._agent_vel
        obs[:, :, 2:4] = self._agent_pos
        obs[:, :, self._lm_slice] = self._lm_rel.reshape(E, N, 2 * N)
        if N > 1:
            # other_j - self_i = -(pos_i - pos_j); negation is exact, so this equals mpe2's value.
            others = np.take(self._delta.reshape(E, N * N, 2), self._other_idx, axis=1)  # (E, N(N-1), 2)
            np.negative(others.reshape(E, N, 2 * (N - 1)), out=obs[:, :, self._other_slice])
            obs[:, :, self._other_slice.stop :] = 0.0  # silent agents: comm state is zeros
        return {
            "obs": obs,
            "state": obs.reshape(E, N * self.obs_dim).copy(),
            "action_mask": self._mask.copy(),
        }

    def _rewards(self) -> np.ndarray:
        """Team rewards of the current state (call right after :meth:`_pairwise`).

        :return: ``(E,)`` float32.
        """
        # Global: minus the sum over landmarks of the distance to the closest agent.
        np.square(self._lm_rel, out=self._lm_sq)
        np.add(self._lm_sq[..., 0], self._lm_sq[..., 1], out=self._lm_dist)
        np.sqrt(self._lm_dist, out=self._lm_dist)  # [e, agent, landmark]
        global_rew = -self._lm_dist.min(axis=1).sum(axis=1)  # (E,)
        # Local: -1 per other agent overlapping this one (diagonal is inf, never counted).
        np.less(self._dist, 2 * _AGENT_SIZE, out=self._collide)
        local = -self._collide.sum(axis=2)  # (E, N)
        lr = self.local_ratio
        np.multiply(local, lr, out=self._rew_agent)
        self._rew_agent += (global_rew * (1 - lr))[:, None]
        team = self._rew_agent.sum(axis=1)
        if self.reward_aggregation == "mean":
            team /= self.N
        return team.astype(np.float32)

    def _physics_step(self, actions: np.ndarray) -> None:
        """Advance every world by one ``World.step`` with the given discrete actions.

        :param actions: ``(E, N)`` integers in ``[0, 5)``.
        """
        force = self._force
        np.take(_ACTION_FORCE, actions, axis=0, out=force)  # (E, N, 2)
        # Soft contact between every agent pair, from the positions before integration
        # (cached by the previous _observe). Force on i from j: c * (p_i - p_j) / d * softplus-penetration.
        k = _CONTACT_MARGIN
        pen = self._pen
        np.subtract(self._dist, 2 * _AGENT_SIZE, out=pen)
        np.negative(pen, out=pen)
        pen /= k
        np.logaddexp(0.0, pen, out=pen)
        pen *= k
        contact = self._contact
        np.multiply(self._delta, _CONTACT_FORCE, out=contact)
        contact /= self._dist[..., None]
        contact *= pen[..., None]
        force += contact.sum(axis=2)
        # Integrate as mpe2: position with the old velocity, then damping, then the force.
        np.multiply(self._agent_vel, _DT, out=self._tmp2)
        self._agent_pos += self._tmp2
        self._agent_vel *= 1 - _DAMPING
        force /= _AGENT_MASS
        force *= _DT
        self._agent_vel += force
        # simple_spread agents have no max_speed, so velocities are not clipped.

    # ------------------------------------------------------------------ VecEnv API
    def step_wait(self) -> DictStepReturn:
        """Step every world with the stored actions, auto-resetting finished ones.

        :return: observations (dict batch), rewards ``(n_envs,)`` float32, dones ``(n_envs,)`` bool,
            infos (list of dicts; finished worlds get ``terminal_observation`` and ``TimeLimit.truncated``).
        """
        self._physics_step(self._pending_actions())
        self._steps += 1
        obs = self._observe()
        rewards = self._rewards()
        dones = self._steps >= self.max_cycles  # mpe2 truncates at max_cycles; it never terminates
        infos: list[dict[str, Any]] = [{"TimeLimit.truncated": bool(done)} for done in dones]
        obs = self._auto_reset(obs, dones, infos)
        return obs, rewards, dones, infos

    # ------------------------------------------------------------------ state access
    def set_state(
        self,
        env_idx: int,
        agent_pos: np.ndarray,
        agent_vel: np.ndarray,
        landmark_pos: np.ndarray,
        steps: int | None = None,
    ) -> dict[str, np.ndarray]:
        """Overwrite the state of one world (e.g. copied from an mpe2 env).

        :param env_idx: world index.
        :param agent_pos: ``(N, 2)`` agent positions.
        :param agent_vel: ``(N, 2)`` agent velocities.
        :param landmark_pos: ``(N, 2)`` landmark positions.
        :param steps: steps already taken in this episode; ``None`` keeps the current count.
        :return: that world's observation (dict without batch axis).
        """
        if not is_int(env_idx) or not 0 <= env_idx < self.num_envs:
            raise ValueError(f"env_idx must be in [0, {self.num_envs}), got {env_idx!r}.")
        arrays = {"agent_pos": agent_pos, "agent_vel": agent_vel, "landmark_pos": landmark_pos}
        for name, arr in arrays.items():
            if np.shape(arr) != (self.N, 2):
                raise ValueError(f"{name} must have shape ({self.N}, 2), got {np.shape(arr)}.")
        if steps is not None and (not is_int(steps) or not 0 <= steps < self.max_cycles):
            raise ValueError(f"steps must be in [0, max_cycles={self.max_cycles}), got {steps!r}.")
        self._agent_pos[env_idx] = agent_pos
        self._agent_vel[env_idx] = agent_vel
        self._landmark_pos[env_idx] = landmark_pos
        if steps is not None:
            self._steps[env_idx] = steps
        obs = self._observe()
        return {key: value[env_idx].copy() for key, value in obs.items()}

    def get_state(self, env_idx: int) -> dict[str, Any]:
        """Copy out the state of one world.

        :param env_idx: world index.
        :return: ``agent_pos``, ``agent_vel``, ``landmark_pos`` (``(N, 2)`` float64) and ``steps``.
        """
        return {
            "agent_pos": self._agent_pos[env_idx].copy(),
            "agent_vel": self._agent_vel[env_idx].copy(),
            "landmark_pos": self._landmark_pos[env_idx].copy(),
            "steps": int(self._steps[env_idx]),
        }
