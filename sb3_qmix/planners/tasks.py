"""Task adapters: read a planner's world view (positions, velocities) out of observations.

A planner never touches the simulator; it sees only what the learner sees, the
batched observation Dict of :class:`sb3_qmix.envs.ParallelEnvAdapter`. A task adapter
knows one environment's observation layout and physics, so planners stay generic.
Other environments plug in with :func:`register_task`.
"""

from __future__ import annotations

import contextlib
import re
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass(frozen=True)
class WorldView:
    """What a planner knows about a batch of worlds.

    :param agent_pos: agent positions, shape (n_envs, n_agents, 2)
    :param agent_vel: agent velocities, shape (n_envs, n_agents, 2)
    :param landmark_pos: landmark (goal) positions, shape (n_envs, n_landmarks, 2)
    """

    agent_pos: np.ndarray
    agent_vel: np.ndarray
    landmark_pos: np.ndarray

    @property
    def n_envs(self) -> int:
        """:return: number of environments in the batch"""
        return self.agent_pos.shape[0]

    @property
    def n_agents(self) -> int:
        """:return: number of agents per environment"""
        return self.agent_pos.shape[1]


@dataclass(frozen=True)
class PointMassDynamics:
    """Discrete-action point-mass physics (MPE's ``World.integrate_state``).

    One env step is ``p' = p + dt * v`` then ``v' = (1 - damping) * v + dt * accel / mass * d``
    with ``d`` the unit direction of the discrete action. The position is updated with the
    *old* velocity, so an action first moves the agent one step later: planners that
    ignore this overshoot.

    :param dt: simulation time step
    :param damping: fraction of velocity lost per step
    :param accel: force of a move action (MPE's ``sensitivity``)
    :param mass: agent mass
    :param action_dirs: unit direction of each discrete action, shape (n_actions, 2)
    """

    dt: float = 0.1
    damping: float = 0.25
    accel: float = 5.0
    mass: float = 1.0
    # 0 no-op, 1 -x (left), 2 +x (right), 3 -y (down), 4 +y (up): MPE's discrete actions
    action_dirs: np.ndarray = field(
        default_factory=lambda: np.array([[0.0, 0.0], [-1.0, 0.0], [1.0, 0.0], [0.0, -1.0], [0.0, 1.0]])
    )

    @property
    def n_actions(self) -> int:
        """:return: number of discrete actions"""
        return len(self.action_dirs)

    @property
    def top_speed(self) -> float:
        """:return: distance per step under constant thrust (steady state)"""
        return self.dt * self.dt * self.accel / self.mass / self.damping

    def rollout(self, pos: np.ndarray, vel: np.ndarray, first_action_dirs: np.ndarray, n_steps: int) -> np.ndarray:
        """Predict positions when one action is taken now and the agent coasts afterwards.

        :param pos: positions, shape (..., 2)
        :param vel: velocities, shape (..., 2)
        :param first_action_dirs: direction of the action taken now, shape (..., 2)
        :param n_steps: number of env steps to predict
        :return: predicted positions after steps 1..n_steps, shape (n_steps, ..., 2)
        """
        out = np.empty((n_steps,) + np.broadcast_shapes(pos.shape, first_action_dirs.shape))
        force = first_action_dirs * (self.dt * self.accel / self.mass)
        for k in range(n_steps):
            pos = pos + self.dt * vel
            vel = (1.0 - self.damping) * vel + (force if k == 0 else 0.0)
            out[k] = pos
        return out


class TaskAdapter(ABC):
    """Reads one environment's observations into a :class:`WorldView`.

    :param dynamics: the environment's movement physics
    :param agent_radius: collision radius of one agent (two agents collide when their
        centres are closer than twice this)
    """

    #: human-readable name, used in error messages
    name: str = "task"
    #: whether :meth:`parse` reads the per-agent observations (what BasePlanner subclasses plan from)
    reads_observations: bool = True

    def __init__(self, dynamics: PointMassDynamics | None = None, agent_radius: float = 0.15) -> None:
        self.dynamics = dynamics if dynamics is not None else PointMassDynamics()
        self.agent_radius = agent_radius

    @abstractmethod
    def parse(self, obs: np.ndarray) -> WorldView:
        """Turn per-agent observations into a world view.

        :param obs: per-agent observations, shape (n_envs, n_agents, obs_dim)
        :return: the world view of every environment in the batch
        :raises ValueError: if the observations do not have this task's layout
        """


class SimpleSpreadTask(TaskAdapter):
    """MPE ``simple_spread`` (any N, full observability, discrete actions).

    Each agent observes ``[self_vel(2), self_pos(2), landmark_rel_pos(2N),
    other_agent_rel_pos(2(N-1)), comm(2(N-1))]``, so ``obs_dim = 6N`` and the N
    landmarks sit at ``self_pos + landmark_rel_pos``.

    :param dynamics: movement physics; MPE defaults when omitted
    :param agent_radius: agent size (0.15 in simple_spread)
    :param check_consistency: verify that all agents agree on the landmark positions and on
        each other's positions; this catches a different environment with a coincidentally
        matching ``obs_dim`` and agents stacked out of ``possible_agents`` order
    :param atol: tolerance of the consistency check (observations are float32)
    """

    name = "simple_spread"

    def __init__(
        self,
        dynamics: PointMassDynamics | None = None,
        agent_radius: float = 0.15,
        check_consistency: bool = True,
        atol: float = 1e-3,
    ) -> None:
        super().__init__(dynamics, agent_radius)
        self.check_consistency = check_consistency
        self.atol = atol

    def parse(self, obs: np.ndarray) -> WorldView:
        """Parse simple_spread observations.

        :param obs: per-agent observations, shape (n_envs, n_agents, 6 * n_agents)
        :return: the world view; ``landmark_pos`` has shape (n_envs, n_agents, 2)
        :raises ValueError: if the shape or content does not match simple_spread's layout
        """
        obs = np.asarray(obs, dtype=np.float64)
        if obs.ndim != 3:
            raise ValueError(
                f"SimpleSpreadTask expects observations of shape (n_envs, n_agents, obs_dim), "
                f"got shape {obs.shape}; add the batch axis for a single environment."
            )
        n_envs, n_agents, obs_dim = obs.shape
        if obs_dim % 6 != 0 or obs_dim // 6 != n_agents:
            n_guess = obs_dim // 6 if obs_dim % 6 == 0 else None
            raise ValueError(
                f"SimpleSpreadTask cannot parse obs_dim={obs_dim} for {n_agents} agents: simple_spread "
                f"with N agents observes self_vel(2) + self_pos(2) + landmark_rel_pos(2N) + "
                f"other_agent_rel_pos(2(N-1)) + comm(2(N-1)) = 6N values, so N={n_agents} needs "
                f"obs_dim={6 * n_agents}"
                + (f" (obs_dim={obs_dim} would mean N={n_guess} agents)" if n_guess else "")
                + ". Use full observability (num_agent_neighbors=None, num_landmark_neighbors=None) "
                "or register a task adapter for this layout with register_task()."
            )
        n = n_agents
        vel = obs[:, :, 0:2]  # (n_envs, N, 2)
        pos = obs[:, :, 2:4]  # (n_envs, N, 2)
        landmark_rel = obs[:, :, 4 : 4 + 2 * n].reshape(n_envs, n, n, 2)  # (env, agent, landmark, 2)
        landmarks_seen = pos[:, :, None, :] + landmark_rel  # each agent's estimate of every landmark
        if self.check_consistency and n_envs > 0:
            self._check(obs, pos, landmarks_seen)
        return WorldView(agent_pos=pos, agent_vel=vel, landmark_pos=landmarks_seen.mean(axis=1))

    def _check(self, obs: np.ndarray, pos: np.ndarray, landmarks_seen: np.ndarray) -> None:
        """Raise if the agents' observations disagree about the world (see ``check_consistency``)."""
        n_envs, n, _ = pos.shape
        scale = 1.0 + np.abs(landmarks_seen).max()  # float32 error grows with magnitude
        if np.abs(landmarks_seen - landmarks_seen[:, :1]).max() > self.atol * scale:
            raise ValueError(
                "SimpleSpreadTask: agents disagree about landmark positions, so these are not "
                "simple_spread observations (or not fully observable ones); register a task "
                "adapter for this environment with register_task()."
            )
        if n > 1:
            other_rel = obs[:, :, 4 + 2 * n : 4 + 2 * n + 2 * (n - 1)].reshape(n_envs, n, n - 1, 2)
            # agent i lists the others in world order, skipping itself
            others = np.array([[j for j in range(n) if j != i] for i in range(n)])  # (N, N-1)
            expected = pos[:, others, :] - pos[:, :, None, :]  # (n_envs, N, N-1, 2)
            if np.abs(other_rel - expected).max() > self.atol * scale:
                raise ValueError(
                    "SimpleSpreadTask: the agents' relative positions of each other do not match "
                    "their own positions; stack per-agent observations in env.possible_agents "
                    "order (as ParallelEnvAdapter does)."
                )


TaskLike = str | TaskAdapter | Any  # a name, an adapter, or an env to read the name from
_REGISTRY: dict[str, Callable[[], TaskAdapter]] = {}


def _normalise(name: str) -> str:
    """``"simple_spread_v3"`` and ``"simple_spread"`` name the same task."""
    return re.sub(r"_v\d+$", "", name.strip().lower())


def register_task(name: str, adapter: TaskAdapter | Callable[[], TaskAdapter]) -> None:
    """Make a task adapter available to planners under an environment name.

    :param name: the environment's name (``env.metadata["name"]``); a ``_vN`` version
        suffix is ignored, so ``"simple_spread"`` covers ``"simple_spread_v3"``
    :param adapter: an adapter instance, or a class / zero-argument factory creating one
    """
    if isinstance(adapter, TaskAdapter):
        instance = adapter
        factory: Callable[[], TaskAdapter] = lambda: instance  # noqa: E731
    elif callable(adapter):
        factory = adapter  # type: ignore[assignment]
    else:
        raise TypeError(f"register_task needs a TaskAdapter or a factory of one, got {type(adapter).__name__}")
    _REGISTRY[_normalise(name)] = factory


def _env_name(env: Any) -> str | None:
    """Find ``metadata["name"]`` through vec-env, gymnasium and PettingZoo wrappers."""
    seen: set[int] = set()
    stack = [env]
    while stack:
        obj = stack.pop()
        if obj is None or id(obj) in seen:
            continue
        seen.add(id(obj))
        if hasattr(obj, "get_attr") and hasattr(obj, "num_envs"):  # SB3 VecEnv
            for attr in ("metadata", "unwrapped"):
                with contextlib.suppress(Exception):  # a VecEnv without that attribute
                    stack.extend(obj.get_attr(attr, indices=[0]))
        metadata = getattr(obj, "metadata", None)
        if isinstance(metadata, dict) and isinstance(metadata.get("name"), str):
            return metadata["name"]
        if isinstance(obj, dict) and isinstance(obj.get("name"), str):
            return obj["name"]
        for attr in ("par_env", "parallel_env", "aec_env", "env", "venv"):
            stack.append(getattr(obj, attr, None))
        if hasattr(obj, "unwrapped") and obj.unwrapped is not obj:
            stack.append(obj.unwrapped)
    return None


def get_task(name_or_env: TaskLike) -> TaskAdapter:
    """Look up the task adapter for an environment.

    :param name_or_env: a registered name (``"simple_spread_v3"``), an adapter (returned
        as is), or an environment (PettingZoo, gymnasium or SB3 VecEnv) whose
        ``metadata["name"]`` is registered
    :return: the task adapter
    :raises ValueError: if no adapter is registered for the environment
    """
    if isinstance(name_or_env, TaskAdapter):
        return name_or_env
    name = name_or_env if isinstance(name_or_env, str) else _env_name(name_or_env)
    if name is None:
        raise ValueError(
            f"Cannot tell which task {type(name_or_env).__name__} is: it has no metadata['name']. "
            f"Pass the task name (one of {sorted(_REGISTRY)}) or a TaskAdapter instance."
        )
    factory = _REGISTRY.get(_normalise(name))
    if factory is None:
        raise ValueError(
            f"No planner task adapter is registered for environment {name!r} (registered: "
            f"{sorted(_REGISTRY)}). A planner needs to know where agents and goals are: subclass "
            f"sb3_qmix.planners.TaskAdapter with a parse(obs) -> WorldView method for this "
            f"observation layout and call sb3_qmix.planners.register_task({_normalise(name)!r}, "
            f"YourTask())."
        )
    return factory()


register_task("simple_spread", SimpleSpreadTask)
