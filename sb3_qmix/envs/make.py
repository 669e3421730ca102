"""Build PettingZoo envs by name and stack them into SB3 VecEnvs, one env (not one agent) per slot."""

from __future__ import annotations

import importlib
import os
import warnings
from collections.abc import Callable
from typing import Any

from pettingzoo.utils.env import AECEnv, ParallelEnv
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecEnv, VecMonitor

from sb3_qmix.envs.adapter import ParallelEnvAdapter, is_parallel_env
from sb3_qmix.envs.gymma import gymma_factory
from sb3_qmix.envs.mpe2_versions import (
    SIMPLE_SPREAD_NAMES,
    is_mpe2_shaped,
    is_simple_spread,
    mpe2_import_problem,
    resolve_mpe2_name,
)
from sb3_qmix.envs.suggest import unknown_env_name_message, unknown_gym_id_message
from sb3_qmix.envs.vec_lbf import VecLbf, lbf_port_kwargs, lbf_port_problem
from sb3_qmix.envs.vec_rware import VecRware, rware_port_kwargs, rware_port_problem
from sb3_qmix.envs.vec_simple_spread import VecSimpleSpread

EnvSpec = str | Callable[..., ParallelEnv] | ParallelEnv

# Envs shipped with this package, addressed by name like the mpe2 ones.
BUILTIN_ENVS = {"two_step_v0": "sb3_qmix.envs.two_step:parallel_env"}


def _import_factory(path: str) -> Callable[..., Any]:
    module_name, _, attr = path.partition(":")
    try:
        module = importlib.import_module(module_name)
        return getattr(module, attr)
    except (ImportError, AttributeError) as exc:
        raise ValueError(
            f"Cannot import env factory {path!r} ({exc}). Fix: give 'package.module:function' "
            "where function returns a PettingZoo ParallelEnv."
        ) from exc


def _importable(module: str) -> bool:
    try:
        importlib.import_module(module)
    except ImportError:
        return False
    return True


def env_factory(env: str | Callable[..., Any]) -> Callable[..., Any]:
    """Turn an env name or import path into a callable that builds the PettingZoo env.

    :param env: an mpe2 module name (``"simple_spread_v3"``; a name of the other mpe2 line, such as
        ``"simple_spread_v4"`` on mpe2 1.1, builds the installed version, see
        :mod:`~sb3_qmix.envs.mpe2_versions`), a built-in name (``"two_step_v0"``),
        a ``"package.module:factory"`` path, a gymnasium multi-agent env as ``"module:gym_id"``
        (EPyMARL's convention, e.g. ``"rware:rware-tiny-2ag-v2"``; see :mod:`sb3_qmix.envs.gymma`),
        or a callable.
    :return: a callable taking the env kwargs.
    """
    if callable(env) and not is_parallel_env(env):
        return env
    if not isinstance(env, str):
        raise TypeError(
            f"env must be a name, an import path, a callable or a ParallelEnv, got {type(env).__name__}. "
            "Fix: pass e.g. 'simple_spread_v3', 'rware:rware-tiny-2ag-v2' or an object with the ParallelEnv "
            "interface (possible_agents, reset, step, observation_space(agent), action_space(agent))."
        )
    if ":" in env:
        module, _, attr = env.partition(":")
        if attr.isidentifier() and _importable(module) and hasattr(importlib.import_module(module), attr):
            return _import_factory(env)
        factory = gymma_factory(env)
        if factory is not None:
            return factory
        message = unknown_gym_id_message(env)  # a module that imports but registers no such id
        if message is not None:
            raise ValueError(message)
        return _import_factory(env)  # raises, naming the missing factory
    if env in BUILTIN_ENVS:
        return _import_factory(BUILTIN_ENVS[env])
    installed = resolve_mpe2_name(env)
    if installed is None:
        factory = gymma_factory(env)  # an already registered gymnasium id
        if factory is not None:
            return factory
        problem = mpe2_import_problem()
        if problem is not None and is_mpe2_shaped(env):
            raise ImportError(
                f"{env!r} looks like an mpe2 env, and mpe2 cannot be imported ({problem}). Fix: `pip install mpe2` "
                "(a dependency of sb3_qmix; `pip install sb3_qmix` installs it)."
            )
        raise ValueError(unknown_env_name_message(env))
    module = importlib.import_module(f"mpe2.{installed}")
    return module.parallel_env


def make_parallel_env(env: EnvSpec, env_kwargs: dict[str, Any] | None = None) -> ParallelEnv:
    """Build one PettingZoo ``ParallelEnv``.

    :param env: see :func:`env_factory`, or a ready ``ParallelEnv``.
    :param env_kwargs: keyword arguments for the factory.
    :return: the env.
    """
    parallel = env if is_parallel_env(env) or isinstance(env, AECEnv) else env_factory(env)(**(env_kwargs or {}))
    if isinstance(parallel, AECEnv):
        raise TypeError(
            f"{type(parallel).__name__} is an AEC env; QMIX needs a ParallelEnv. Fix: use the module's "
            "`parallel_env()` or `pettingzoo.utils.conversions.aec_to_parallel(env)`."
        )
    return parallel


def _grid_port(
    env: str, env_kwargs: dict[str, Any] | None
) -> tuple[type[VecRware] | type[VecLbf], str, dict[str, Any], str | None] | None:
    """The batched port of a gymma grid world, if ``env`` names one.

    :param env: an env name.
    :param env_kwargs: the user's keyword arguments.
    :return: ``(port class, family, merged kwargs, why the port cannot build them or None)``, or
        ``None`` when ``env`` is no registered rware ``Warehouse`` or lbforaging ``ForagingEnv`` id.
    """
    kwargs = rware_port_kwargs(env, env_kwargs)
    if kwargs is not None:
        return VecRware, "rware", kwargs, rware_port_problem(kwargs)
    kwargs = lbf_port_kwargs(env, env_kwargs)
    if kwargs is not None:
        return VecLbf, "lbforaging", kwargs, lbf_port_problem(kwargs)
    return None


def has_vectorized_port(env: EnvSpec, env_kwargs: dict[str, Any] | None = None) -> bool:
    """Whether :func:`make_ma_vec_env` can build ``env`` as a batched numpy port with these kwargs.

    True for simple_spread with discrete actions (:class:`~sb3_qmix.envs.VecSimpleSpread`), for
    the RWARE variants :class:`~sb3_qmix.envs.VecRware` covers (see :func:`rware_port_problem`)
    and for the LBF variants :class:`~sb3_qmix.envs.VecLbf` covers (see :func:`lbf_port_problem`).

    :param env: an env name (anything else has no port).
    :param env_kwargs: the env's keyword arguments.
    :return: True when ``make_ma_vec_env(env, env_kwargs=env_kwargs, vectorized=True)`` works.
    """
    if not isinstance(env, str):
        return False
    if is_simple_spread(env):
        return not (env_kwargs or {}).get("continuous_actions", False)
    port = _grid_port(env, env_kwargs)
    return port is not None and port[3] is None


def make_ma_vec_env(
    env: EnvSpec,
    n_envs: int = 1,
    seed: int | None = None,
    env_kwargs: dict[str, Any] | None = None,
    vec_env_cls: type[DummyVecEnv] | type[SubprocVecEnv] | None = None,
    reward_aggregation: str = "sum",
    monitor_dir: str | None = None,
    vec_env_kwargs: dict[str, Any] | None = None,
    vectorized: bool | None = None,
) -> VecEnv:
    """Create a VecEnv of :class:`ParallelEnvAdapter`, modelled on SB3's ``make_vec_env``.

    Each slot is one whole multi-agent env wrapped in SB3's ``Monitor`` (team return and length).
    Three envs also have a batched numpy port with the same spaces, observations, rewards and
    episode ends, stepped all at once (``VecMonitor`` keeps the team return and length):

    - RWARE (``"rware:rware-tiny-2ag-v2"`` and the other registered ``Warehouse`` ids):
      :class:`~sb3_qmix.envs.VecRware`, **used by default** (it replays rware step by step, seeds
      included). Variants it does not cover (image or dict observations, ``msg_bits > 0``, a
      custom layout, rendering, ``gymnasium.make`` options such as ``max_episode_steps``) fall back
      to the original env with a warning; a ``vec_env_cls`` or ``vec_env_kwargs`` also selects the
      original.
    - LBF (``"lbforaging:Foraging-8x8-2p-2f-coop-v3"`` and the other registered ``ForagingEnv``
      ids with vector observations): :class:`~sb3_qmix.envs.VecLbf`, **used by default** (it
      replays lbforaging step by step, seeds included). Grid observations, rendering and
      non-square fields fall back to the original env with a warning; ``vec_env_cls`` or
      ``vec_env_kwargs`` select the original too.
    - simple_spread: :class:`~sb3_qmix.envs.VecSimpleSpread`, only with ``vectorized=True``. The
      default stays the PettingZoo env, which evaluations use as the reference.

    :param env: an mpe2 module name, a built-in name, ``"package.module:factory"``, ``"module:gym_id"``
        (a gymnasium multi-agent env, e.g. ``"lbforaging:Foraging-8x8-2p-2f-coop-v3"``), a callable
        returning a ``ParallelEnv``, or one env with the ``ParallelEnv`` interface.
    :param n_envs: number of envs stepped together.
    :param seed: seed of the first env; env ``i`` gets ``seed + i``.
    :param env_kwargs: keyword arguments for the env factory (e.g. ``dict(N=3, max_cycles=25)``).
    :param vec_env_cls: ``DummyVecEnv`` (default) or ``SubprocVecEnv``.
    :param reward_aggregation: ``"sum"`` or ``"mean"`` over agents.
    :param monitor_dir: where ``Monitor`` writes its CSV files (``None``: not written).
    :param vec_env_kwargs: keyword arguments for the VecEnv class.
    :param vectorized: ``True`` for the batched port (an error where there is none), ``False`` for
        one original env per slot, ``None`` (default) for the ports of RWARE and LBF and the original otherwise.
    :return: the VecEnv.
    """
    if n_envs < 1:
        raise ValueError(f"n_envs must be >= 1, got {n_envs}.")
    port = _grid_port(env, env_kwargs) if isinstance(env, str) and vectorized is not False else None
    if port is not None:
        vec = _port_vec_env(env, port, n_envs, seed, reward_aggregation, monitor_dir, vec_env_cls, vec_env_kwargs, vectorized)
        if vec is not None:
            return vec
    elif vectorized:
        return _simple_spread_vec_env(env, n_envs, seed, env_kwargs, reward_aggregation, monitor_dir)
    ready = is_parallel_env(env) or isinstance(env, AECEnv)
    if ready and n_envs > 1:
        raise ValueError("A ready env instance can fill only one slot. Fix: pass its name or factory for n_envs > 1.")
    factory = env if ready else env_factory(env)
    return _slot_vec_env(factory, n_envs, seed, env_kwargs, vec_env_cls, reward_aggregation, monitor_dir, vec_env_kwargs)


def _vec_monitor(vec: VecEnv, monitor_dir: str | None) -> VecMonitor:
    """Wrap a batched port in ``VecMonitor`` (its CSV file goes to ``monitor_dir`` when one is given)."""
    return VecMonitor(vec, filename=os.path.join(monitor_dir, "vec") if monitor_dir else None)


def _port_vec_env(
    env: str,
    port: tuple[type[VecRware] | type[VecLbf], str, dict[str, Any], str | None],
    n_envs: int,
    seed: int | None,
    reward_aggregation: str,
    monitor_dir: str | None,
    vec_env_cls: type[DummyVecEnv] | type[SubprocVecEnv] | None,
    vec_env_kwargs: dict[str, Any] | None,
    vectorized: bool | None,
) -> VecEnv | None:
    """Build the grid world's batched port; ``None`` (after a warning) where the original env is used instead.

    :raises ValueError: with ``vectorized=True`` where the port cannot build ``env`` with these arguments.
    """
    port_cls, family, port_kwargs, problem = port
    if family == "rware" and port_kwargs["msg_bits"] != 0:  # refused here, not after a fallback warning
        raise ValueError(
            f"{env}: msg_bits={port_kwargs['msg_bits']} makes rware's actions MultiDiscrete (a move and a "
            "message); QMIX needs Discrete actions. Fix: msg_bits=0."
        )
    if problem is None and (vec_env_cls is not None or vec_env_kwargs):
        problem = f"{port_cls.__name__} is its own VecEnv (vec_env_cls and vec_env_kwargs do not apply)"
    if problem is None:
        vec: VecEnv = port_cls(
            n_envs=n_envs, reward_aggregation=reward_aggregation, seed=seed, gym_id=env.rpartition(":")[2],
            **port_kwargs,
        )  # fmt: skip
        return _vec_monitor(vec, monitor_dir)
    if vectorized:
        raise ValueError(
            f"vectorized=True, but {port_cls.__name__} cannot build {env!r} with these arguments: {problem}. "
            f"Fix: pass vectorized=False (or leave it unset) to step the original {family} env."
        )
    # stacklevel 3: the caller of make_ma_vec_env
    warnings.warn(f"{env}: {problem}, so the original {family} env is used (vectorized=False).", stacklevel=3)
    return None


def _simple_spread_vec_env(
    env: EnvSpec,
    n_envs: int,
    seed: int | None,
    env_kwargs: dict[str, Any] | None,
    reward_aggregation: str,
    monitor_dir: str | None,
) -> VecEnv:
    """Build :class:`VecSimpleSpread` for ``vectorized=True``, checking ``env`` is simple_spread with discrete actions."""
    if not is_simple_spread(env):
        raise ValueError(
            f"vectorized=True is only available for {' or '.join(map(repr, SIMPLE_SPREAD_NAMES))} and the "
            f"registered rware and lbforaging ids ('rware:rware-tiny-2ag-v2', "
            f"'lbforaging:Foraging-8x8-2p-2f-coop-v3', ...), got {env!r}. "
            "Fix: drop vectorized=True to step the env itself."
        )
    kwargs = dict(env_kwargs or {})
    if kwargs.pop("continuous_actions", False):
        raise ValueError("VecSimpleSpread has discrete actions only. Fix: drop continuous_actions=True.")
    vec = VecSimpleSpread(n_envs=n_envs, reward_aggregation=reward_aggregation, seed=seed, **kwargs)
    return _vec_monitor(vec, monitor_dir)


def _slot_vec_env(
    factory: Any,
    n_envs: int,
    seed: int | None,
    env_kwargs: dict[str, Any] | None,
    vec_env_cls: type[DummyVecEnv] | type[SubprocVecEnv] | None,
    reward_aggregation: str,
    monitor_dir: str | None,
    vec_env_kwargs: dict[str, Any] | None,
) -> VecEnv:
    """Build the VecEnv of one original env per slot, each a :class:`ParallelEnvAdapter` in ``Monitor``."""
    # Build one env now so bad specs fail here with a clear message, not in a subprocess.
    first = ParallelEnvAdapter(make_parallel_env(factory, env_kwargs), reward_aggregation=reward_aggregation)

    def make_slot(rank: int) -> Callable[[], Monitor]:
        def _init() -> Monitor:
            adapter = first if rank == 0 else None
            if adapter is None:
                adapter = ParallelEnvAdapter(make_parallel_env(factory, env_kwargs), reward_aggregation=reward_aggregation)
            path = os.path.join(monitor_dir, str(rank)) if monitor_dir is not None else None
            return Monitor(adapter, filename=path)

        return _init

    vec_env_cls = vec_env_cls or DummyVecEnv
    if vec_env_cls is SubprocVecEnv:
        first.close()
        first = None  # type: ignore[assignment]  # each subprocess builds its own
    vec_env = vec_env_cls([make_slot(i) for i in range(n_envs)], **(vec_env_kwargs or {}))
    vec_env.seed(seed)
    return vec_env


DEFAULT_VECTORIZED_ENVS = 8  # envs stepped together when a batched port is built from a name


def env_from_name(
    name: str, n_envs: int | None, seed: int | None, env_kwargs: dict[str, Any] | None, vectorized: bool | None
) -> VecEnv:
    """The VecEnv QMIX builds from an env name (``QMIX(env=name)`` and ``QMIX.load(env=name)``).

    :param name: an env name for :func:`~sb3_qmix.envs.make_ma_vec_env`.
    :param n_envs: envs stepped together (``None``: 8 for a batched port, else 1).
    :param seed: seed of the first env.
    :param env_kwargs: keyword arguments of the env.
    :param vectorized: use the batched numpy port, :class:`~sb3_qmix.envs.VecSimpleSpread`,
        :class:`~sb3_qmix.envs.VecRware` or :class:`~sb3_qmix.envs.VecLbf` (``None``: wherever one
        covers the env and its kwargs).
    :return: the VecEnv.
    """
    if vectorized is None and has_vectorized_port(name, env_kwargs):  # ports are checked step by step
        vectorized = True
    n_envs = n_envs or (DEFAULT_VECTORIZED_ENVS if vectorized else 1)
    return make_ma_vec_env(name, n_envs=n_envs, seed=seed, env_kwargs=env_kwargs, vectorized=vectorized)
