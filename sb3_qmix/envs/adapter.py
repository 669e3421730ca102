"""A gymnasium view of a cooperative PettingZoo ``ParallelEnv``: one env slot holds the whole team."""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from pettingzoo.utils.env import AECEnv, ParallelEnv

from sb3_qmix.envs.cooperation import competitive_reason
from sb3_qmix.envs.entities import EntityLayout, find_entity_layout

NO_OP = 0  # the action a departed agent is left with; PettingZoo's MPE and most grid envs use 0
_EPISODE_LIMIT_ATTRS = (
    "max_cycles", "max_steps", "max_episode_steps", "_max_episode_steps", "episode_limit", "max_episode_length",
    "time_limit",
)  # fmt: skip
_INNER_ENV_ATTRS = ("unwrapped", "env", "par_env", "parallel_env", "aec_env", "_env")  # where wrapped envs live
_CONFIG_ATTRS = ("config", "grid_config", "env_config", "cfg", "spec")  # objects or dicts holding settings


def _limit_of(obj: Any) -> int | None:
    for attr in _EPISODE_LIMIT_ATTRS:
        value = obj.get(attr) if isinstance(obj, dict) else getattr(obj, attr, None)
        if isinstance(value, (int, np.integer)) and not isinstance(value, bool) and value > 0:
            return int(value)
    return None


def unpack_agent_obs(
    raw: Any, obs_dim: int, available: np.ndarray, flatten: Callable[[Any], np.ndarray] = np.ravel
) -> tuple[np.ndarray, np.ndarray]:
    """One agent's zero-padded observation and action mask from its PettingZoo observation.

    PettingZoo envs with legal-action masks give ``{"observation": ..., "action_mask": ...}``;
    the agent's own mask then narrows ``available`` (actions beyond its length are unavailable).

    :param raw: the agent's observation, or such a dict.
    :param obs_dim: length to pad the flat observation to.
    :param available: ``(n_actions,)`` int8 actions the agent has at all.
    :param flatten: turns the observation into a 1-D array (e.g. ``gymnasium.spaces.flatten``).
    :return: ``(obs_dim,)`` float32 observation and ``(n_actions,)`` int8 mask.
    """
    mask = np.array(available, dtype=np.int8)
    if isinstance(raw, dict) and "action_mask" in raw:
        own = np.asarray(raw["action_mask"], dtype=np.int8).reshape(-1)
        mask[: own.shape[0]] &= own
        mask[own.shape[0] :] = 0
        raw = raw["observation"]
    flat = np.asarray(flatten(raw), dtype=np.float32).reshape(-1)
    padded = np.zeros(obs_dim, dtype=np.float32)
    padded[: flat.shape[0]] = flat
    return padded, mask


def find_episode_limit(parallel_env: Any) -> int | None:
    """The env's time limit, read from whatever it exposes.

    Looks, on the env and the envs it wraps (``unwrapped``, ``env``, ``par_env``, ...), for
    ``max_cycles``, ``max_steps``, ``max_episode_steps`` (also on a gymnasium ``spec``),
    ``episode_limit`` and similar names, then in config objects or dicts (``config``,
    ``grid_config``, ``env_config``, e.g. POGEMA's ``grid_config.max_episode_steps``).

    :param parallel_env: a PettingZoo env or a look-alike.
    :return: the limit in steps, or ``None`` when the env declares none.
    """
    seen: set[int] = set()
    layer, layers = [parallel_env], []
    for _ in range(4):  # breadth-first over wrapper layers: the outermost declaration wins
        nxt: list[Any] = []
        for obj in layer:
            if obj is None or id(obj) in seen or isinstance(obj, (int, float, str)):
                continue
            seen.add(id(obj))
            layers.append(obj)
            nxt.extend(getattr(obj, attr, None) for attr in _INNER_ENV_ATTRS)
        layer = nxt
    for obj in layers:
        limit = _limit_of(obj)
        if limit is not None:
            return limit
    for obj in layers:
        for attr in _CONFIG_ATTRS:
            config = getattr(obj, attr, None)
            if config is not None and not callable(config):
                limit = _limit_of(config)
                if limit is not None:
                    return limit
    return None


def is_parallel_env(env: Any) -> bool:
    """Whether ``env`` is a PettingZoo ``ParallelEnv`` or has its interface without subclassing it.

    Look-alikes (e.g. POGEMA's ``PogemaParallel``) need ``possible_agents``, ``reset``, ``step`` and
    the per-agent ``observation_space(agent)`` / ``action_space(agent)`` methods; AEC envs are not.

    :param env: any object.
    :return: True for a ParallelEnv or a look-alike.
    """
    if isinstance(env, ParallelEnv):
        return True
    if isinstance(env, (AECEnv, gym.Env, type)) or hasattr(env, "agent_selection"):
        return False
    return hasattr(env, "possible_agents") and all(
        callable(getattr(env, name, None)) for name in ("reset", "step", "observation_space", "action_space")
    )


class ParallelEnvAdapter(gym.Env):
    """Wrap a PettingZoo ``ParallelEnv`` so the whole team is one gymnasium env.

    QMIX needs joint transitions and the global state, so a VecEnv slot is one environment,
    never one agent (unlike SuperSuit's parameter-sharing vec env).

    Observation: ``Dict(obs=Box(n_agents, obs_dim), state=Box(state_dim), action_mask=MultiBinary((n_agents, n_actions)))``
    with agents in ``possible_agents`` order. Action: ``MultiDiscrete([n_actions] * n_agents)``.
    Reward: one scalar team reward. Agents with smaller observations or fewer actions are
    zero-padded and their extra actions masked out. An agent that leaves the episode early gets
    a zero observation, only the no-op action (index 0) available, and no share of the reward.

    ``terminated`` is True when every agent terminated; an episode cut by a time limit
    (any agent truncated) is ``truncated``, so learners bootstrap through it.

    :param parallel_env: a PettingZoo ``ParallelEnv`` whose agents have ``Discrete`` actions.
    :param reward_aggregation: ``"sum"`` (default) or ``"mean"`` of the live agents' rewards.
    :param entity_layout: how each agent's observation splits into entities (for ``AttnPolicy``);
        looked up from the env's name when omitted.
    :param check_seeding: on the first ``reset`` with a seed, reset twice with that seed and warn
        when the observations differ (the env ignores ``reset(seed=...)``, so runs are not reproducible).
    """

    metadata = {"render_modes": ["human", "rgb_array"]}

    def __init__(
        self,
        parallel_env: ParallelEnv,
        reward_aggregation: str = "sum",
        entity_layout: EntityLayout | None = None,
        check_seeding: bool = True,
    ) -> None:
        super().__init__()
        self._check_env(parallel_env, reward_aggregation)
        self.parallel_env = parallel_env
        self.reward_aggregation = reward_aggregation
        self.possible_agents: list[str] = list(parallel_env.possible_agents)
        self.n_agents = len(self.possible_agents)
        if self.n_agents == 0:
            raise ValueError("The env has no agents (`possible_agents` is empty).")
        self._read_agent_spaces(parallel_env)
        self._read_state_space(parallel_env)
        self._build_spaces()
        self.render_mode = getattr(parallel_env, "render_mode", None)
        self.max_episode_length = find_episode_limit(parallel_env)
        self.entity_layout = entity_layout or find_entity_layout(parallel_env, self.obs_dim, self.n_agents)
        self._live: list[bool] = [False] * self.n_agents
        self._terminated: list[bool] = [False] * self.n_agents
        self.check_seeding = check_seeding
        self.ignores_seed: bool | None = None  # set by the first seeded reset when check_seeding

    # ------------------------------------------------------------------ construction
    @staticmethod
    def _check_env(parallel_env: Any, reward_aggregation: str) -> None:
        """Check that ``parallel_env`` is a ParallelEnv and the aggregation is known; warn when the env is competitive."""
        if isinstance(parallel_env, AECEnv):
            raise TypeError(
                "ParallelEnvAdapter needs a PettingZoo ParallelEnv, got an AEC env "
                f"({type(parallel_env).__name__}). Fix: use the module's `parallel_env()` constructor, "
                "or convert with `pettingzoo.utils.conversions.aec_to_parallel(env)`."
            )
        if not is_parallel_env(parallel_env):
            raise TypeError(
                f"ParallelEnvAdapter needs a PettingZoo ParallelEnv, got {type(parallel_env).__name__}. "
                "Fix: pass e.g. `sb3_qmix.envs.make_parallel_env('simple_spread_v3')`, an object with its "
                "interface (possible_agents, reset, step, observation_space(agent), action_space(agent)), or "
                "build a gymnasium multi-agent env with make_ma_vec_env('module:gym_id')."
            )
        if reward_aggregation not in ("sum", "mean"):
            raise ValueError(f"reward_aggregation must be 'sum' or 'mean', got {reward_aggregation!r}.")
        competitive = competitive_reason(parallel_env)
        if competitive is not None:
            warnings.warn(
                f"{competitive}. The adapter sums every agent's reward into one team reward, which QMIX "
                "maximises: opposing rewards cancel out, so the learned policy serves no side. Fix: use a "
                "cooperative env (e.g. simple_spread, simple_reference, simple_speaker_listener).",
                stacklevel=3,
            )

    def _read_agent_spaces(self, parallel_env: ParallelEnv) -> None:
        """Read each agent's action count and observation size (checking the actions are Discrete), and the padded sizes."""
        self._obs_dims: list[int] = []
        self._n_actions: list[int] = []
        self._obs_spaces: list[spaces.Space] = []  # each agent's observation space, without its action mask
        for agent in self.possible_agents:
            act_space = parallel_env.action_space(agent)
            if not isinstance(act_space, spaces.Discrete):
                raise ValueError(
                    f"Agent {agent!r} has a {type(act_space).__name__} action space; QMIX needs Discrete actions. "
                    "Fix: build the env with discrete actions (for MPE: `continuous_actions=False`; for rware: "
                    "`msg_bits=0`, as its messages make the actions MultiDiscrete)."
                )
            self._n_actions.append(int(act_space.n))
            obs_space = parallel_env.observation_space(agent)
            if isinstance(obs_space, spaces.Dict) and "action_mask" in obs_space.spaces:
                obs_space = obs_space["observation"]  # PettingZoo's convention for envs with legal-action masks
            self._obs_spaces.append(obs_space)
            self._obs_dims.append(int(spaces.flatdim(obs_space)))
        self.obs_dim = max(self._obs_dims)
        self.n_actions = max(self._n_actions)
        self.heterogeneous = len(set(self._obs_dims)) > 1 or len(set(self._n_actions)) > 1

    def _read_state_space(self, parallel_env: ParallelEnv) -> None:
        """Read the global state's size from the env's ``state_space``, else the concatenated observations."""
        self._state_dim = self.n_agents * self.obs_dim
        state_space = getattr(parallel_env, "state_space", None)
        self._env_has_state = isinstance(state_space, spaces.Box)
        if self._env_has_state:
            self._state_dim = int(np.prod(state_space.shape))
        # mpe2's state() is by definition the concatenation of all agents' observations and costs
        # as much as observing them again (a third of the env's step time): rebuild it from them.
        self._state_is_concat = (
            type(getattr(parallel_env, "unwrapped", parallel_env)).__module__.startswith("mpe2.")
            and not self.heterogeneous
            and self._state_dim == self.n_agents * self.obs_dim
        )

    def _build_spaces(self) -> None:
        """Build the team's observation and action spaces and the mask of the actions each agent really has."""
        self.observation_space = spaces.Dict(
            {
                "obs": spaces.Box(-np.inf, np.inf, (self.n_agents, self.obs_dim), np.float32),
                "state": spaces.Box(-np.inf, np.inf, (self._state_dim,), np.float32),
                "action_mask": spaces.MultiBinary((self.n_agents, self.n_actions)),
            }
        )
        self.action_space = spaces.MultiDiscrete([self.n_actions] * self.n_agents)
        # Actions each agent really has (padded ones are never available).
        self._static_mask = np.zeros((self.n_agents, self.n_actions), dtype=np.int8)
        for i, n in enumerate(self._n_actions):
            self._static_mask[i, :n] = 1

    @property
    def agent_obs_dims(self) -> list[int]:
        """Each agent's flat observation length, before padding to ``obs_dim``."""
        return list(self._obs_dims)

    # ------------------------------------------------------------------ helpers
    def _agent_obs(self, agent_index: int, raw: Any) -> tuple[np.ndarray, np.ndarray]:
        space = self._obs_spaces[agent_index]
        return unpack_agent_obs(raw, self.obs_dim, self._static_mask[agent_index], lambda x: spaces.flatten(space, x))

    def _pack(self, raw_obs: dict[str, Any]) -> dict[str, np.ndarray]:
        # An agent's last observation is kept on the step it leaves (a time-limit cut bootstraps
        # from it, with its real action mask); a terminated agent is left with only the no-op.
        obs = np.zeros((self.n_agents, self.obs_dim), dtype=np.float32)
        mask = np.zeros((self.n_agents, self.n_actions), dtype=np.int8)
        for i, agent in enumerate(self.possible_agents):
            if agent in raw_obs:
                obs[i], mask[i] = self._agent_obs(i, raw_obs[agent])
            if self._terminated[i] or agent not in raw_obs:
                mask[i] = 0
                mask[i, NO_OP] = 1
        if self._env_has_state and not self._state_is_concat:
            state = np.asarray(self.parallel_env.state(), dtype=np.float32).reshape(-1)
        else:
            state = obs.reshape(-1).copy()
        return {"obs": obs, "state": state, "action_mask": mask}

    # ------------------------------------------------------------------ gym API
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Reset the wrapped env.

        :param seed: seed forwarded to ``parallel_env.reset``.
        :param options: options forwarded to ``parallel_env.reset``.
        :return: the Dict observation and an info dict with the per-agent infos.
        """
        super().reset(seed=seed)
        raw_obs, infos = self.parallel_env.reset(seed=seed, options=options)
        if seed is not None and self.check_seeding and self.ignores_seed is None:
            first = self._start(raw_obs)
            raw_obs, infos = self.parallel_env.reset(seed=seed, options=options)
            second = self._start(raw_obs)
            self.ignores_seed = not all(np.array_equal(first[k], second[k]) for k in ("obs", "state"))
            if self.ignores_seed:
                warnings.warn(
                    f"{type(self.parallel_env).__name__} ignores reset(seed=...): two resets with seed {seed} gave "
                    "different observations, so runs with this env are not reproducible (and re-seeded evaluations "
                    "do not replay the same episodes). Fix: make the env's reset(seed=...) seed its random "
                    "generator and depend on nothing else (e.g. not on the previous episode).",
                    stacklevel=2,
                )
            return second, {"agent_infos": infos}
        return self._start(raw_obs), {"agent_infos": infos}

    def _start(self, raw_obs: dict[str, Any]) -> dict[str, np.ndarray]:
        """Check the agent set after a reset and pack the first observation."""
        agents = list(self.parallel_env.agents)
        if set(agents) != set(self.possible_agents):
            raise ValueError(
                f"After reset the env has agents {agents}, but it declared possible_agents {self.possible_agents}. "
                "QMIX needs the same agent set every episode (agents may leave during one). "
                "Fix: make `reset` start every episode with all `possible_agents`."
            )
        self._live = [True] * self.n_agents
        self._terminated = [False] * self.n_agents
        return self._pack(raw_obs)

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        """Step all live agents with one joint action.

        :param action: ``(n_agents,)`` integer actions in ``possible_agents`` order.
        :return: observation, team reward, terminated, truncated, info (``agent_rewards``: ``(n_agents,)``).
        """
        action = np.asarray(action).reshape(self.n_agents)
        joint = {
            agent: int(action[i])
            for i, agent in enumerate(self.possible_agents)
            if self._live[i] and agent in self.parallel_env.agents
        }
        raw_obs, rewards, terminations, truncations, infos = self.parallel_env.step(joint)
        agent_rewards = np.zeros(self.n_agents, dtype=np.float32)
        any_truncated = False
        for i, agent in enumerate(self.possible_agents):
            if agent not in joint:
                continue
            agent_rewards[i] = float(rewards.get(agent, 0.0))
            if terminations.get(agent, False) or truncations.get(agent, False):
                self._live[i] = False
                any_truncated = any_truncated or bool(truncations.get(agent, False))
                self._terminated[i] = not truncations.get(agent, False)
        n_acting = max(len(joint), 1)
        team_reward = float(agent_rewards.sum())
        if self.reward_aggregation == "mean":
            team_reward /= n_acting
        done = not any(self._live) or len(self.parallel_env.agents) == 0
        truncated = done and any_truncated
        terminated = done and not truncated
        return self._pack(raw_obs), team_reward, terminated, truncated, {"agent_rewards": agent_rewards, "agent_infos": infos}

    def render(self) -> Any:
        """Render through the wrapped env (its ``render_mode`` decides the output)."""
        return self.parallel_env.render()

    def close(self) -> None:
        """Close the wrapped env."""
        self.parallel_env.close()
