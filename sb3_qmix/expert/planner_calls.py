"""Asking the planner: one call for a batch of envs, within a timeout, with every failure counted."""

from __future__ import annotations

import concurrent.futures
import time
import warnings
from collections.abc import Callable
from typing import Any

import numpy as np


def available_actions(actions: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Which joint actions are valid.

    :param actions: ``(k, n_agents)`` int actions.
    :param mask: ``(k, n_agents, n_actions)`` available actions.
    :return: ``(k,)`` True where every agent's action is in range and available.
    """
    n_actions = mask.shape[-1]
    in_range = (actions >= 0) & (actions < n_actions)
    picked = np.take_along_axis(mask, np.clip(actions, 0, n_actions - 1)[..., None], axis=-1)[..., 0]
    return (in_range & picked.astype(bool)).all(axis=-1)


class PlannerCaller:
    """Calls ``planner.predict`` (or the planner itself) and checks what comes back.

    A call that raises, takes longer than ``timeout``, returns actions of the wrong shape or type,
    or actions unavailable under the action mask is a failure of the envs concerned: they are
    counted in ``n_failures`` (the first one warns once) and those envs use the agents' actions.
    A call that timed out runs on in a worker thread; while it does, the expert counts as
    unavailable (failures) rather than queued.

    :param planner: an object with ``predict(observation) -> (actions, state)``, or a callable ``observation -> actions``.
    :param timeout: seconds a call may take (``None``: no limit, no thread).
    :param ties: call ``planner.predict_with_ties(observation) -> (actions, ties)`` instead, which also
        tells the actions as good as each planned one (the grid planners'
        :meth:`~sb3_qmix.planners.grid.GridPlanner.predict_with_ties`).
    """

    def __init__(self, planner: Any, timeout: float | None = None, ties: bool = False) -> None:
        if not (hasattr(planner, "predict") or callable(planner)):
            raise TypeError(
                f"planner must have predict(observation) or be callable, got {type(planner).__name__}. "
                "Fix: pass e.g. sb3_qmix.planners.AStarPlanner()."
            )
        if ties and not hasattr(planner, "predict_with_ties"):
            raise TypeError(
                f"label_ties=True needs a planner with predict_with_ties(observation), and {type(planner).__name__} "
                "has none. Fix: use a grid planner (LbfPlanner, RwarePlanner), or label_ties=False."
            )
        self.ties = bool(ties)
        if timeout is not None and timeout <= 0:
            raise ValueError(f"planner_timeout must be > 0 seconds or None, got {timeout}.")
        self.planner = planner
        self.timeout = timeout
        self.n_failures = 0
        self.seconds = 0.0  # the planner's wall time
        self._warned = False
        self._executor: concurrent.futures.ThreadPoolExecutor | None = None
        self._running: concurrent.futures.Future[Any] | None = None

    def start(self) -> None:
        """Start the worker thread that enforces ``timeout`` (when one is set)."""
        if self.timeout is not None and self._executor is None:
            self._executor = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="expert-planner")

    def close(self) -> None:
        """Stop the worker thread (a call still running is abandoned)."""
        if self._executor is not None:
            self._executor.shutdown(wait=False, cancel_futures=True)
            self._executor, self._running = None, None

    def fail(self, count: int, reason: str) -> None:
        """Count ``count`` failed queries; warn about the first."""
        self.n_failures += count
        if not self._warned:
            self._warned = True
            warnings.warn(
                f"ExpertExplorationCallback: the planner failed ({reason}); those envs use the agents' own "
                "actions. Later failures are only counted (n_failures, logged as expert/failures).",
                RuntimeWarning,
                stacklevel=3,
            )

    def _call(self, fn: Callable[..., Any], *args: Any) -> Any:
        if self._executor is None:
            return fn(*args)
        if self._running is not None and not self._running.done():
            raise TimeoutError("the planner is still busy with an earlier call that timed out")
        self._running = self._executor.submit(fn, *args)
        try:
            return self._running.result(timeout=self.timeout)
        except concurrent.futures.TimeoutError:
            raise TimeoutError(f"no answer within planner_timeout={self.timeout} s") from None

    def ask(self, obs: dict[str, np.ndarray], envs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Ask once for ``envs`` of the batch observation ``obs``.

        :return: ``(len(envs), n_agents)`` int64 actions, ``(len(envs),)`` which of them are valid,
            and with ``ties`` the ``(len(envs), n_agents, n_actions)`` bool actions as good as each
            (all False on invalid rows; ``None`` without ``ties``).
        """
        mask = np.asarray(obs["action_mask"])
        shape = (envs.size, mask.shape[1])
        no_ties = np.zeros((*shape, mask.shape[2]), dtype=bool) if self.ties else None
        fail = np.zeros(shape, dtype=np.int64), np.zeros(envs.size, dtype=bool), no_ties
        if self.ties:
            fn = self.planner.predict_with_ties
        else:
            fn = self.planner.predict if hasattr(self.planner, "predict") else self.planner
        batch = {key: value[envs] for key, value in obs.items()}
        start = time.perf_counter()
        try:
            out = self._call(fn, batch)
        except Exception as exc:  # noqa: BLE001 (any planner error falls back to the agents)
            self.fail(envs.size, f"{type(exc).__name__}: {exc}")
            return fail
        finally:
            self.seconds += time.perf_counter() - start
        ties = None
        if no_ties is not None:
            try:
                out, ties = out
                ties = np.asarray(ties)
                if ties.shape != no_ties.shape:
                    raise ValueError(f"ties of shape {ties.shape}, expected {no_ties.shape}")
            except (TypeError, ValueError) as exc:  # not an (actions, ties) pair of the right shapes
                self.fail(envs.size, f"predict_with_ties returned no usable (actions, ties): {exc}")
                return fail
            ties = ties.astype(bool)
        out = out[0] if isinstance(out, tuple) else out
        try:
            arr = np.asarray(out)
            ok_shape = arr.shape == shape and (np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.floating))
        except Exception:  # noqa: BLE001 (ragged or exotic objects)
            ok_shape = False
        if not ok_shape:
            self.fail(envs.size, f"returned actions of shape {getattr(out, 'shape', type(out).__name__)}, expected {shape}")
            return fail
        if np.issubdtype(arr.dtype, np.floating):
            arr = np.where(np.isfinite(arr) & (arr == np.round(arr)), arr, -1)
        ints = arr.astype(np.int64)
        ok = available_actions(ints, np.asarray(obs["action_mask"])[envs].astype(bool))
        if not ok.all():
            bad = int(np.flatnonzero(~ok)[0])
            reason = f"action {ints[bad].tolist()} for env {int(envs[bad])} is not available under its action mask"
            self.fail(int((~ok).sum()), reason)
        if ties is not None:
            ties[~ok] = False
        return ints, ok, ties
