"""The SB3 ``VecEnv`` plumbing of the batched numpy ports (:class:`~sb3_qmix.envs.VecSimpleSpread`, ...).

A batched port keeps all its worlds in the arrays of one object, so the per-env calls of SB3's
``VecEnv`` (attributes, methods, wrappers) have one shared answer, and seeding means re-creating
one random generator per world. That part is written here once, with the small helpers the ports
share (argument checks, the observation space, the team reward, the registry look-up).
"""

from __future__ import annotations

import importlib
import numbers
from abc import abstractmethod
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.envs.registration import EnvSpec
from gymnasium.utils import seeding
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices

__all__ = ["BatchedVecEnv", "DictObs", "DictStepReturn", "is_int", "registered_spec"]

# Narrower than SB3's VecEnvObs / VecEnvStepReturn: observations are always a dict batch.
DictObs = dict[str, np.ndarray]
DictStepReturn = tuple[DictObs, np.ndarray, np.ndarray, list[dict[str, Any]]]


def is_int(value: Any) -> bool:
    """:return: whether ``value`` is an integer and not a bool (what counts and seeds must be)"""
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def registered_spec(gym_id: str, package: str, entry_point: str) -> EnvSpec | None:
    """The gymnasium spec of ``gym_id`` when ``package`` registers it with ``entry_point``.

    :param gym_id: e.g. ``"rware-tiny-2ag-v2"`` or ``"rware:rware-tiny-2ag-v2"``.
    :param package: the package whose import registers the ids (e.g. ``"rware"``).
    :param entry_point: the env the port reproduces (e.g. ``"rware.warehouse:Warehouse"``).
    :return: the spec, or ``None`` when the id names another module, the package is not
        installed, or the id is not registered with that entry point.
    """
    module, _, name = gym_id.rpartition(":")
    if module and module.split(".")[0] != package:
        return None
    try:
        importlib.import_module(package)  # registers the ids
    except ImportError:
        return None
    spec = gym.registry.get(name)
    if spec is None or spec.entry_point != entry_point:
        return None
    return spec


class BatchedVecEnv(VecEnv):
    """Base of the batched ports: ``n_envs`` worlds held in one object's arrays, stepped as one batch.

    It answers SB3's per-env calls for all worlds at once (:meth:`get_attr`, :meth:`set_attr`,
    :meth:`env_method`, :meth:`env_is_wrapped`), checks and stores the joint actions
    (:meth:`step_async`), seeds world ``i`` with ``seed + i`` (:meth:`seed`, then :meth:`reset`)
    from one ``numpy.random.Generator`` per world in ``self._rngs``, and refuses to render.
    A subclass provides:

    - ``__init__``: check its arguments (``n_envs``, ``reward_aggregation`` and the seed with
      :meth:`_check_args`, or one by one), set :attr:`n_agents` and :attr:`n_actions`, then call
      ``super().__init__(n_envs, observation_space, action_space, seed)`` (the observation space
      typically from :meth:`_agents_observation_space`);
    - :meth:`_reset_worlds`: start new episodes in some worlds, drawing from ``self._rngs[e]``
      in the original env's order (so that a seeded world replays the original's resets);
    - :meth:`_observe`: the observation batch of the current state;
    - ``step_wait``: step every world with :meth:`_pending_actions`, set each info's
      ``"TimeLimit.truncated"``, and start new episodes in the finished worlds with :meth:`_auto_reset`;
    - optionally the texts of its errors: :attr:`actions_fix`, :attr:`render_fix`, :attr:`agents_name`,
      :attr:`worlds_name`.

    :param n_envs: number of worlds.
    :param observation_space: the space of one world's observation.
    :param action_space: the space of one world's joint action.
    :param seed: seed of world 0 (world ``i`` gets ``seed + i``); ``None`` for random seeds.
    """

    render_mode: str | None = None  # read by VecEnv.__init__ through get_attr
    #: agents per world (set by the subclass)
    n_agents: int
    #: discrete actions per agent (set by the subclass)
    n_actions: int
    #: ``"sum"`` or ``"mean"`` (set by a subclass that uses :meth:`_team_reward`)
    reward_aggregation: str
    #: the end of the error for out-of-range actions: what to pass instead (what the actions mean)
    actions_fix: str = "pass integer action indices in [0, n_actions)."
    #: the end of the error that :meth:`get_images` raises: how to look at episodes instead
    render_fix: str = "build the original env to look at episodes."
    #: what the errors about the actions' shape call the number of agents
    agents_name: str = "n_agents"
    #: what the error of :meth:`set_attr` calls the worlds
    worlds_name: str = "worlds"

    def __init__(
        self, n_envs: int, observation_space: spaces.Space, action_space: spaces.Space, seed: int | None = None
    ) -> None:
        super().__init__(n_envs, observation_space, action_space)
        self._rngs = [seeding.np_random(None if seed is None else seed + i)[0] for i in range(n_envs)]
        self._actions: np.ndarray | None = None  # stored by step_async for step_wait

    @classmethod
    def _check_args(cls, n_envs: Any, reward_aggregation: Any, seed: Any) -> None:
        """Check the arguments every port takes, in this order.

        :raises ValueError: see :meth:`_check_n_envs`, :meth:`_check_reward_aggregation`, :meth:`_check_seed`.
        """
        cls._check_n_envs(n_envs)
        cls._check_reward_aggregation(reward_aggregation)
        cls._check_seed(seed)

    @staticmethod
    def _check_n_envs(n_envs: Any) -> None:
        """:raises ValueError: unless ``n_envs`` is a positive integer"""
        if not is_int(n_envs) or n_envs < 1:
            raise ValueError(f"n_envs must be a positive integer, got {n_envs!r}. Fix: pass e.g. n_envs=8.")

    @staticmethod
    def _check_reward_aggregation(reward_aggregation: Any) -> None:
        """:raises ValueError: unless ``reward_aggregation`` is ``"sum"`` or ``"mean"``"""
        if reward_aggregation not in ("sum", "mean"):
            raise ValueError(
                f"reward_aggregation must be 'sum' or 'mean', got {reward_aggregation!r}. "
                "Fix: pass reward_aggregation='sum' (team total) or 'mean' (per-agent average)."
            )

    @staticmethod
    def _check_seed(seed: Any) -> None:
        """:raises ValueError: unless ``seed`` is ``None`` or a non-negative integer"""
        if seed is not None and (not is_int(seed) or seed < 0):
            raise ValueError(f"seed must be None or a non-negative integer, got {seed!r}. Fix: pass e.g. seed=0.")

    def _agents_observation_space(self, obs_dim: int, state_dim: int) -> spaces.Dict:
        """The observation space of one world, as ``ParallelEnvAdapter`` builds it (needs :attr:`n_agents`, :attr:`n_actions`).

        :param obs_dim: length of one agent's observation.
        :param state_dim: length of the global state.
        :return: ``Dict(obs=Box((n_agents, obs_dim)), state=Box((state_dim,)),
            action_mask=MultiBinary((n_agents, n_actions)))``.
        """
        n, n_actions = self.n_agents, self.n_actions
        return spaces.Dict(
            {
                "obs": spaces.Box(-np.inf, np.inf, (n, obs_dim), np.float32),
                "state": spaces.Box(-np.inf, np.inf, (state_dim,), np.float32),
                "action_mask": spaces.MultiBinary((n, n_actions)),
            }
        )

    def _pending_actions(self) -> np.ndarray:
        """:return: the actions stored by :meth:`step_async`, ``(n_envs, n_agents)`` int64, taken (once)

        :raises RuntimeError: when none are stored
        """
        if self._actions is None:
            raise RuntimeError("step_wait() called without step_async(). Fix: call step(actions) or step_async first.")
        actions, self._actions = self._actions, None
        return actions

    def _team_reward(self, agent_rewards: np.ndarray) -> np.ndarray:
        """The team reward: the sum of ``agent_rewards`` ``(n_envs, n_agents)`` over the agents, or their
        mean with ``reward_aggregation="mean"``.

        :return: ``(n_envs,)`` float32
        """
        team = agent_rewards.sum(axis=1)
        if self.reward_aggregation == "mean":
            team /= self.n_agents
        return team.astype(np.float32)

    def _auto_reset(self, obs: DictObs, dones: np.ndarray, infos: list[dict[str, Any]]) -> DictObs:
        """Start new episodes in the finished worlds, as SB3's ``DummyVecEnv`` does.

        :param obs: the observation batch after the step.
        :param dones: ``(n_envs,)`` bool, the worlds whose episode ended.
        :param infos: the step's infos; a finished world's gets its last observation as
            ``terminal_observation`` (a dict without batch axis).
        :return: ``obs``, observed again after the resets when a world finished.
        """
        if dones.any():
            done_idx = np.flatnonzero(dones)
            for e in done_idx:
                infos[e]["terminal_observation"] = {key: value[e].copy() for key, value in obs.items()}
            self._reset_worlds(done_idx)
            obs = self._observe()
        return obs

    @abstractmethod
    def _reset_worlds(self, env_indices: Sequence[int] | np.ndarray) -> None:
        """Start new episodes in some worlds, drawing from their generators as the original env does.

        :param env_indices: worlds to reset.
        """

    @abstractmethod
    def _observe(self) -> DictObs:
        """:return: the observation batch of the current state (dict of arrays with a leading ``n_envs`` axis)."""

    # ------------------------------------------------------------------ VecEnv API
    def step_async(self, actions: np.ndarray) -> None:
        """Check and store the joint actions for ``step_wait``.

        :param actions: ``(n_envs, n_agents)`` (or ``(n_envs * n_agents,)``) integers in ``[0, n_actions)``.
        :raises ValueError: for another number of actions, non-integers or values out of range.
        """
        agents, n_agents, n_actions = self.agents_name, self.n_agents, self.n_actions
        a = np.asarray(actions)
        if a.size != self.num_envs * n_agents:
            raise ValueError(
                f"Expected {self.num_envs} x {n_agents} actions (n_envs x {agents}), got shape {a.shape}. "
                f"Fix: pass one MultiDiscrete action of length {agents} per env."
            )
        a = a.reshape(self.num_envs, n_agents)
        if a.dtype.kind not in "iu" and not np.array_equal(a, np.round(a)):
            raise ValueError(f"Actions must be integers in [0, {n_actions}). Fix: pass integer action indices.")
        a = a.astype(np.int64)
        if a.min() < 0 or a.max() >= n_actions:
            raise ValueError(
                f"Actions must be in [0, {n_actions}), got values in [{a.min()}, {a.max()}]. Fix: {self.actions_fix}"
            )
        self._actions = a

    def reset(self) -> DictObs:
        """Reset every world, using the seeds set by :meth:`seed` (once) where given.

        Options set with ``set_options`` are ignored (the original envs' resets ignore them too).

        :return: the observation batch (dict of arrays with a leading ``n_envs`` axis).
        """
        for e, s in enumerate(self._seeds):
            if s is not None:
                self._rngs[e] = seeding.np_random(int(s))[0]
        self._reset_worlds(np.arange(self.num_envs))
        self._reset_seeds()
        self._reset_options()
        self.reset_infos = [{} for _ in range(self.num_envs)]
        return self._observe()

    def step(self, actions: np.ndarray) -> DictStepReturn:
        """Step every world (``step_async`` then ``step_wait``).

        :param actions: ``(n_envs, n_agents)`` integer actions.
        :return: see :meth:`step_wait`.
        """
        self.step_async(actions)
        return self.step_wait()  # type: ignore[return-value]

    def seed(self, seed: int | None = None) -> Sequence[int | None]:
        """Seed world ``i`` with ``seed + i`` at the next :meth:`reset` (SB3 >= 2 semantics).

        :param seed: base seed; ``None`` draws a random one.
        :return: the per-world seeds.
        """
        self._check_seed(seed)
        return super().seed(None if seed is None else int(seed))

    def close(self) -> None:
        """Nothing to release."""

    def get_images(self) -> Sequence[np.ndarray | None]:
        """Rendering is not supported.

        :raises NotImplementedError: always.
        """
        raise NotImplementedError(f"{type(self).__name__} does not render. Fix: {self.render_fix}")

    def render(self, mode: str | None = None) -> np.ndarray | None:
        """Rendering is not supported.

        :param mode: ignored.
        :raises NotImplementedError: always.
        """
        return self.get_images()  # type: ignore[return-value]

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """Read an attribute; all worlds share one object, so the value is repeated per index.

        :param attr_name: attribute name (e.g. ``"n_agents"``, ``"render_mode"``, ``"max_episode_length"``).
        :param indices: worlds to read.
        :return: one value per index.
        :raises AttributeError: if the attribute does not exist.
        """
        value = getattr(self, attr_name)
        return [value for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        """Set an attribute; all worlds share it, so ``indices`` must cover every world.

        :param attr_name: attribute name.
        :param value: new value.
        :param indices: must be ``None`` or all worlds.
        """
        if sorted(self._get_indices(indices)) != list(range(self.num_envs)):
            raise ValueError(
                f"{type(self).__name__} {self.worlds_name} share their attributes, "
                "so set_attr cannot change a subset of them. "
                "Fix: call set_attr with indices=None."
            )
        setattr(self, attr_name, value)

    def env_method(
        self, method_name: str, *method_args: Any, indices: VecEnvIndices = None, **method_kwargs: Any
    ) -> list[Any]:
        """Call a method of this batched env once; the result is repeated per index.

        :param method_name: method name.
        :param method_args: positional arguments.
        :param indices: worlds the caller asks about.
        :param method_kwargs: keyword arguments.
        :return: one (shared) result per index.
        """
        result = getattr(self, method_name)(*method_args, **method_kwargs)
        return [result for _ in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices: VecEnvIndices = None) -> list[bool]:
        """No gymnasium wrappers exist inside.

        :param wrapper_class: wrapper type.
        :param indices: worlds to check.
        :return: ``False`` per index.
        """
        return [False for _ in self._get_indices(indices)]
