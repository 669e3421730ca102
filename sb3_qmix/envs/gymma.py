"""Gymnasium multi-agent envs (EPyMARL's "gymma" convention) as PettingZoo ``ParallelEnv``\\ s.

RWARE, LBF and many grid worlds are one ``gymnasium.Env`` for the whole team: ``Tuple`` observation
and action spaces with one entry per agent, a list of rewards and one ``done`` flag. They are
addressed as ``"module:gym_id"`` (the module is imported, which registers its ids), e.g.
``"rware:rware-tiny-2ag-v2"`` or ``"lbforaging:Foraging-8x8-2p-2f-coop-v3"``.

Both RWARE and LBF report their time limit as ``done=True, truncated=False``. The wrapper reads
the env's own step counter and limit and reports such an end as a truncation, so QMIX bootstraps
through it (EPyMARL treats it as terminal).
"""

from __future__ import annotations

import importlib
import os
import sys
import traceback
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from pettingzoo.utils.env import ParallelEnv

from sb3_qmix.envs import grid_states

# (step counter, its limit) attribute pairs that envs use for episode cuts: a ``done`` while a
# counter has reached its limit is a truncation. Looked up on every wrapper layer.
TIME_LIMIT_ATTRS: tuple[tuple[str, str], ...] = (
    ("_cur_steps", "max_steps"),  # rware
    ("_cur_inactive_steps", "max_inactivity_steps"),  # rware: no delivery for that long
    ("current_step", "_max_episode_steps"),  # lbforaging
    ("_elapsed_steps", "_max_episode_steps"),  # gymnasium.wrappers.TimeLimit
    ("current_step", "max_episode_steps"),
    ("steps", "max_steps"),
    ("step_count", "max_steps"),
    ("t", "episode_limit"),
)

#: env family (top-level module of the unwrapped env's class) -> ``(state_fn(env), state_dim_fn(env))``
GLOBAL_STATES: dict[str, tuple[Callable[[Any], np.ndarray], Callable[[Any], int]]] = {
    "rware": (grid_states.rware_state, lambda e: grid_states.rware_state_dim(e.n_agents, *e.grid_size)),
    "lbforaging": (grid_states.lbf_state, lambda e: grid_states.lbf_state_dim(len(e.players), e.max_num_food)),
}

#: env family -> ``finished(env)``: True when a ``done`` is the task's real end, even on the last step
TASK_FINISHED: dict[str, Callable[[Any], bool]] = {
    "lbforaging": lambda e: int(np.asarray(e.field).sum()) == 0,  # all food collected
}


def _lbf_forget_positions(env: Any) -> None:
    # LBF spawns players away from the previous episode's positions, so reset(seed=s) depends on
    # the last episode and re-seeded evaluations would not replay the same episodes.
    for player in env.players:
        player.position = None


#: env family -> ``before_reset(env)``, to make ``reset(seed=s)`` depend on ``s`` only
BEFORE_RESET: dict[str, Callable[[Any], None]] = {"lbforaging": _lbf_forget_positions}


def use_headless_pyglet() -> bool:
    """Switch pyglet to headless (EGL) rendering on a Linux machine without a display.

    RWARE and LBF draw their ``rgb_array`` frames in a pyglet window, which needs an X display;
    pyglet's headless mode draws the same frames through EGL instead. pyglet picks its backend when
    ``pyglet.window`` (or ``canvas``, ``gl``) is first imported, so this changes nothing once that
    happened, and it leaves a machine with a ``DISPLAY`` alone.

    :return: True when headless mode was switched on here.
    """
    if not sys.platform.startswith("linux") or os.environ.get("DISPLAY"):
        return False
    if any(name in sys.modules for name in ("pyglet.window", "pyglet.canvas", "pyglet.gl")):
        return False  # the user's own pyglet setup stands
    try:
        import pyglet
    except ImportError:
        return False  # the env's own import error says what to install
    pyglet.options["headless"] = True
    return True


def _from_pyglet(exc: BaseException | None) -> bool:
    """Whether ``exc``, or an exception it was raised from, came out of pyglet (a missing EGL or display)."""
    seen: set[int] = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        if any(f"{os.sep}pyglet{os.sep}" in frame.filename for frame in traceback.extract_tb(exc.__traceback__)):
            return True
        exc = exc.__cause__ or exc.__context__
    return False


def _layers(env: Any) -> list[Any]:
    """The wrapper chain from the outermost gymnasium wrapper to the unwrapped env."""
    out, seen = [], set()
    while env is not None and id(env) not in seen:
        out.append(env)
        seen.add(id(env))
        env = getattr(env, "env", None)
    return out


def _positive_int(value: Any) -> int | None:
    return int(value) if isinstance(value, (int, np.integer)) and not isinstance(value, bool) and value > 0 else None


def gym_time_limit(env: gym.Env) -> int | None:
    """The shortest step limit a gymnasium env (or one of its wrappers, or its spec) declares.

    :param env: the env.
    :return: the limit in steps, or ``None`` when none is declared.
    """
    limits = []
    for layer in _layers(env):
        for _, limit_attr in TIME_LIMIT_ATTRS:
            if limit_attr == "max_inactivity_steps":
                continue  # an inactivity cut is not a fixed episode length
            limit = _positive_int(getattr(layer, limit_attr, None))
            if limit is not None:
                limits.append(limit)
    spec = getattr(env, "spec", None)
    if spec is not None and _positive_int(getattr(spec, "max_episode_steps", None)):
        limits.append(int(spec.max_episode_steps))
    return min(limits) if limits else None


def hit_time_limit(env: gym.Env) -> bool:
    """Whether one of the env's step counters has reached its limit (see :data:`TIME_LIMIT_ATTRS`).

    :param env: the env, just after a step.
    :return: True when the episode was cut by a limit.
    """
    for layer in _layers(env):
        for counter_attr, limit_attr in TIME_LIMIT_ATTRS:
            counter, limit = getattr(layer, counter_attr, None), _positive_int(getattr(layer, limit_attr, None))
            if limit is not None and isinstance(counter, (int, np.integer)) and counter >= limit:
                return True
    return False


class GymmaParallelEnv(ParallelEnv):
    """A gymnasium multi-agent env with ``Tuple`` spaces as a PettingZoo ``ParallelEnv``.

    Agents are ``agent_0 ... agent_{n-1}`` in the env's order. Every agent gets the same
    ``terminations`` / ``truncations`` flag: a ``done`` while one of the env's step counters has
    reached its limit (:func:`hit_time_limit`) is a truncation, unless the task is known to be
    finished (LBF: no food left); a ``truncated`` from the env (e.g. gymnasium's ``TimeLimit``)
    stays one. ``metadata["name"]`` is the env's family (the top-level module of its class, e.g.
    ``"rware"``), which is what planners and entity layouts are registered under.

    For LBF, players forget their previous positions before each reset: LBF itself spawns them
    away from the last episode's positions, which makes ``reset(seed=s)`` depend on more than ``s``.

    ``state()`` is the global state of :mod:`sb3_qmix.envs.grid_states` for RWARE and LBF (with a
    Box ``state_space``); other envs have none and the adapter concatenates the observations.

    :param env: the gymnasium env (e.g. from ``gymnasium.make``).
    :param state_fn: ``state_fn(unwrapped_env) -> np.ndarray`` to override the global state; its
        length is read from one call after the first reset.
    """

    def __init__(self, env: gym.Env, state_fn: Callable[[Any], np.ndarray] | None = None) -> None:
        obs_space, act_space = env.observation_space, env.action_space
        if not (isinstance(obs_space, spaces.Tuple) and isinstance(act_space, spaces.Tuple)):
            raise TypeError(
                f"{type(env.unwrapped).__name__} is not a multi-agent gymnasium env: it needs Tuple observation and "
                f"action spaces with one entry per agent, got {type(obs_space).__name__} and {type(act_space).__name__}. "
                "Fix: pass a PettingZoo ParallelEnv, or a gymnasium env with one Tuple entry per agent."
            )
        if len(obs_space.spaces) != len(act_space.spaces):
            raise ValueError(f"{len(obs_space.spaces)} observation spaces but {len(act_space.spaces)} action spaces.")
        self.env = env
        unwrapped = env.unwrapped
        self.family = type(unwrapped).__module__.split(".")[0]
        self.possible_agents = [f"agent_{i}" for i in range(len(act_space.spaces))]
        self.agents: list[str] = []
        self._obs_spaces = dict(zip(self.possible_agents, obs_space.spaces, strict=False))
        self._act_spaces = dict(zip(self.possible_agents, act_space.spaces, strict=False))
        spec = getattr(env, "spec", None)
        self.metadata = {
            **dict(getattr(unwrapped, "metadata", {}) or {}),
            "name": self.family,
            "gym_id": getattr(spec, "id", None),
        }
        self.render_mode = getattr(env, "render_mode", None)
        #: the episode length the env declares (its own counter's limit, a wrapper's or its spec's)
        self.max_episode_steps = gym_time_limit(env)
        known = GLOBAL_STATES.get(self.family)
        self._state_fn = state_fn or (known[0] if known else None)
        if self._state_fn is not None:
            dim = known[1](unwrapped) if state_fn is None and known else None
            if dim is None:  # a user state_fn: measure it once
                env.reset()
                dim = int(np.asarray(self._state_fn(unwrapped)).size)
            self.state_space = spaces.Box(-np.inf, np.inf, (dim,), np.float32)
        self._finished = TASK_FINISHED.get(self.family)
        self._before_reset = BEFORE_RESET.get(self.family)

    def observation_space(self, agent: str) -> spaces.Space:
        """:return: the agent's observation space."""
        return self._obs_spaces[agent]

    def action_space(self, agent: str) -> spaces.Space:
        """:return: the agent's action space."""
        return self._act_spaces[agent]

    def state(self) -> np.ndarray:
        """:return: the global state (see the class docstring)."""
        if self._state_fn is None:
            raise AttributeError(f"{self.metadata.get('gym_id') or self.family} has no global state.")
        return np.asarray(self._state_fn(self.env.unwrapped), dtype=np.float32).reshape(-1)

    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[dict[str, Any], dict[str, Any]]:
        """Reset the env.

        :return: per-agent observations and infos.
        """
        if self._before_reset is not None:
            self._before_reset(self.env.unwrapped)
        obs, info = self.env.reset(seed=seed, options=options)
        self.agents = list(self.possible_agents)
        return dict(zip(self.agents, obs, strict=False)), {agent: dict(info) for agent in self.agents}

    def step(self, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        """Step all agents (a missing agent takes action 0).

        :return: observations, rewards, terminations, truncations, infos (PettingZoo's order).
        """
        joint = tuple(actions.get(agent, 0) for agent in self.possible_agents)
        obs, rewards, done, truncated, info = self.env.step(joint)
        rewards = np.broadcast_to(np.asarray(rewards, dtype=np.float64), (len(self.possible_agents),))
        done, truncated = bool(np.all(done)), bool(np.all(truncated))
        if done and not truncated and hit_time_limit(self.env):
            truncated = not (self._finished is not None and self._finished(self.env.unwrapped))
        terminated = done and not truncated
        agents = self.agents
        out = (
            dict(zip(agents, obs, strict=False)),
            {agent: float(r) for agent, r in zip(agents, rewards, strict=False)},
            {agent: terminated for agent in agents},
            {agent: truncated for agent in agents},
            {agent: dict(info) for agent in agents},
        )
        if terminated or truncated:
            self.agents = []
        return out

    def render(self) -> Any:
        """Render through the env; RWARE and LBF take the mode as an argument.

        For ``render_mode="rgb_array"`` pyglet is switched to headless rendering when there is no
        display (:func:`use_headless_pyglet`).

        :raises RuntimeError: when pyglet cannot draw (no display and no EGL), saying what to install.
        """
        unwrapped = self.env.unwrapped
        if self.render_mode == "rgb_array":
            use_headless_pyglet()
            try:
                return unwrapped.render(mode="rgb_array")
            except TypeError:
                pass
            except Exception as exc:
                if not _from_pyglet(exc):
                    raise
                if os.environ.get("DISPLAY"):
                    where = f"the display {os.environ['DISPLAY']}"
                    fix = "check DISPLAY, or unset it to render headless through EGL"
                else:
                    where, fix = "EGL (there is no DISPLAY, so pyglet renders headless)", "install EGL"
                raise RuntimeError(
                    f"{self.metadata.get('gym_id') or self.family} cannot draw rgb_array frames through {where}: "
                    f"{type(exc).__name__}: {exc}. Fix: {fix} (Debian/Ubuntu: apt-get install libegl1), or run under a "
                    "virtual display (apt-get install xvfb; xvfb-run -a ...)."
                ) from exc
        return self.env.render()

    def close(self) -> None:
        """Close the env."""
        self.env.close()


def make_gymma(key: str, **kwargs: Any) -> GymmaParallelEnv:
    """Build ``"module:gym_id"`` (or a registered ``gym_id``) as a :class:`GymmaParallelEnv`.

    :param key: e.g. ``"rware:rware-tiny-2ag-v2"``; the module is imported first, which registers its ids.
    :param kwargs: passed to ``gymnasium.make`` (the env's keyword arguments, ``max_episode_steps``,
        ``render_mode``...); gymnasium's passive env checker is off unless ``disable_env_checker=False``
        (it warns about the list of rewards every multi-agent env returns).
    :return: the env.
    """
    module, _, gym_id = key.rpartition(":")
    if module:
        importlib.import_module(module)
    kwargs.setdefault("disable_env_checker", True)
    return GymmaParallelEnv(gym.make(gym_id, **kwargs))


def gymma_factory(key: str) -> Callable[..., GymmaParallelEnv] | None:
    """A factory for ``key`` when it names a gymnasium id, ``None`` otherwise.

    :param key: ``"module:gym_id"`` or ``"gym_id"``.
    :return: ``factory(**kwargs)`` building the env, or ``None`` if ``gym_id`` is not registered
        after importing ``module``.
    :raises ValueError: when ``module`` cannot be imported.
    """
    module, _, gym_id = key.rpartition(":")
    if module:
        try:
            importlib.import_module(module)
        except ImportError as exc:
            extra = {"rware": "rware", "lbforaging": "lbf"}.get(module.split(".")[0])
            hint = f" Fix: pip install 'sb3_qmix[{extra}]'." if extra else f" Fix: install the package providing {module!r}."
            raise ValueError(f"Cannot import {module!r} for env {key!r} ({exc}).{hint}") from exc
    if gym_id not in gym.registry:
        return None

    def factory(**kwargs: Any) -> GymmaParallelEnv:
        return make_gymma(key, **kwargs)

    factory.__qualname__ = factory.__name__ = f"make_gymma[{key}]"
    return factory
