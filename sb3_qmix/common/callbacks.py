"""Expert exploration: an SB3 callback that lets a planner act where the QMIX ensemble is unsure."""

from __future__ import annotations

import concurrent.futures
import json
import math
import os
import warnings
from collections.abc import Callable
from typing import Any, TextIO

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

ObsSlice = dict[str, np.ndarray]  # one env's observation: obs (n_agents, obs_dim), state, action_mask
Recorder = Callable[[ObsSlice, np.ndarray], None]

MIN_ADAPTIVE_SAMPLES = 100  # uncertainties seen before an adaptive threshold is trusted


class ExpertExplorationCallback(BaseCallback):
    """Hand the joint action of uncertain envs to an expert planner while QMIX learns.

    At every acting step QMIX computes, per env, the std over its mixer ensemble of ``Q_tot`` at
    the greedy joint action (``QMIX(..., ensemble_size=K)``, ``K >= 2``). Where it exceeds the
    threshold, the planner chooses the joint action instead of the agents; the transition is
    stored with ``replay_buffer.expert = 1``, and an optional large-margin loss (``expert_margin``)
    teaches the agents the expert's actions. The callback installs QMIX's ``expert_hook`` when
    training starts and removes it when training ends; evaluation (``model.predict``, e.g. in an
    ``EvalCallback``) never asks the expert.

    Counting: a *query* is one env step handed to the expert (``n_queries``; failed ones included),
    ``n_expert_steps`` the successful ones (the expert-flagged transitions in the buffer),
    ``n_plans`` the queries that started a new plan, ``n_failures`` the failed ones. All count over
    every step this callback has seen (``n_steps``), warm-up included.

    :param planner: a :class:`~sb3_qmix.planners.BasePlanner` or any object whose
        ``predict(observation) -> (actions, state)`` takes the adapter's Dict observation batched over
        envs, or a callable ``observation -> actions``. If it also has
        ``predict_plan(observation, horizon) -> (n_envs, horizon, n_agents)`` and ``plan_horizon > 1``,
        each plan is asked for once and then followed open loop.
    :param uncertainty_threshold: ``"adaptive"`` (default): a running ``1 - p`` quantile of the
        uncertainties, with ``p`` chosen so that about ``target_query_rate`` of the steps go to the
        expert whatever the scale of the Q values; or an absolute float in env reward units (an
        absolute 1 on Q values in the hundreds asks the expert at every step: the paper's bug).
        The running quantile starts at the quantile of the last ``window`` uncertainties seen when
        warm-up ends and then follows the Robbins-Monro update ``log t += adapt_rate * (1[u > t] - p)``
        per free env and step: a window quantile lags behind uncertainties that grow or shrink as
        the ensemble trains (measured: 2.6-3.8x the target rate), the update stays within ~10% of it.
    :param target_query_rate: fraction of env steps the adaptive threshold aims to hand to the expert.
    :param max_query_fraction: hard budget: ``n_queries <= max_query_fraction * n_steps`` at every step;
        the most uncertain envs go first, plans already running before them.
    :param warmup_steps: no queries before the model's ``num_timesteps`` reaches this (``None``: the
        model's ``learning_starts``, while the ensemble has not been trained).
    :param query_schedule: optional decay: a function of SB3's progress remaining (1 -> 0) giving the
        probability in [0, 1] that an eligible new query is made (e.g.
        ``stable_baselines3.common.utils.LinearSchedule(1.0, 0.0, 1.0)`` fades the expert out).
    :param plan_horizon: steps an env stays with the expert once it is handed over, without a new
        uncertainty check (per env; a plan ends early at the episode's end or on a failure).
    :param expert_margin: weight ``lambda`` of QMIX's large-margin loss on expert steps while this
        callback trains (``None``: keep the model's ``expert_margin``, 0 = off by default).
    :param margin: the margin ``l(a_E, a)`` of that loss (DQfD: 0.8).
    :param planner_timeout: seconds a planner call may take (``None``: no limit). A call that takes
        longer counts as a failure; it runs on in a worker thread, and while it does the expert is
        treated as unavailable (failures) rather than queued.
    :param window: number of recent per-env uncertainties the adaptive threshold starts from.
    :param adapt_rate: step size of the adaptive threshold's update, in log units (0.1: the threshold
        rises by ~10% per crossing; 0.05 measured ~20% over the target rate while uncertainties grew 13x).
    :param record: keep every successful expert step in ``expert_transitions`` (a list of dicts with
        ``obs``, ``state``, ``action_mask``, ``actions``, ``timestep``).
    :param record_path: append every successful expert step to this JSONL file, one object per line
        with ``obs``, ``action_mask``, ``actions`` (lists) and ``timestep``.
    :param recorder: called as ``recorder(obs_env_slice, actions)`` for every successful expert step
        (see :meth:`on_expert_step`), e.g. to build a fine-tuning dataset.
    :param seed: seed of the ``query_schedule`` draws (``None``: the model's seed).
    :param verbose: 1 prints a summary when training ends.
    """

    def __init__(
        self,
        planner: Any,
        uncertainty_threshold: float | str = "adaptive",
        target_query_rate: float = 0.1,
        max_query_fraction: float = 0.25,
        warmup_steps: int | None = None,
        query_schedule: Callable[[float], float] | None = None,
        plan_horizon: int = 1,
        expert_margin: float | None = None,
        margin: float = 0.8,
        planner_timeout: float | None = None,
        window: int = 2_000,
        adapt_rate: float = 0.1,
        record: bool = False,
        record_path: str | os.PathLike[str] | None = None,
        recorder: Recorder | None = None,
        seed: int | None = None,
        verbose: int = 0,
    ) -> None:
        super().__init__(verbose)
        if not (hasattr(planner, "predict") or callable(planner)):
            raise TypeError(
                f"planner must have predict(observation) or be callable, got {type(planner).__name__}. "
                "Fix: pass e.g. sb3_qmix.planners.AStarPlanner()."
            )
        if isinstance(uncertainty_threshold, str):
            if uncertainty_threshold != "adaptive":
                raise ValueError(f"uncertainty_threshold must be 'adaptive' or a number, got {uncertainty_threshold!r}.")
        elif not (isinstance(uncertainty_threshold, (int, float)) and uncertainty_threshold >= 0):
            raise ValueError(f"uncertainty_threshold must be 'adaptive' or a number >= 0, got {uncertainty_threshold!r}.")
        if not 0.0 < target_query_rate <= 1.0:
            raise ValueError(f"target_query_rate must be in (0, 1], got {target_query_rate}.")
        if not 0.0 <= max_query_fraction <= 1.0:
            raise ValueError(f"max_query_fraction must be in [0, 1], got {max_query_fraction}.")
        if int(plan_horizon) != plan_horizon or plan_horizon < 1:
            raise ValueError(f"plan_horizon must be an integer >= 1, got {plan_horizon}.")
        if warmup_steps is not None and warmup_steps < 0:
            raise ValueError(f"warmup_steps must be >= 0 or None, got {warmup_steps}.")
        if (expert_margin is not None and expert_margin < 0) or margin < 0:
            raise ValueError(f"expert_margin and margin must be >= 0, got {expert_margin}, {margin}.")
        if planner_timeout is not None and planner_timeout <= 0:
            raise ValueError(f"planner_timeout must be > 0 seconds or None, got {planner_timeout}.")
        if window < 10:
            raise ValueError(f"window must be >= 10, got {window}.")
        if adapt_rate <= 0:
            raise ValueError(f"adapt_rate must be > 0, got {adapt_rate}.")
        self.planner = planner
        self.uncertainty_threshold = uncertainty_threshold
        self.target_query_rate = float(target_query_rate)
        self.max_query_fraction = float(max_query_fraction)
        self.warmup_steps = warmup_steps
        self.query_schedule = query_schedule
        self.plan_horizon = int(plan_horizon)
        self.expert_margin = expert_margin
        self.margin = float(margin)
        self.planner_timeout = planner_timeout
        self.window = int(window)
        self.adapt_rate = float(adapt_rate)
        self.record = record
        self.record_path = record_path
        self.recorder = recorder
        self.seed = seed

        self.n_steps = 0
        self.n_queries = 0
        self.n_expert_steps = 0
        self.n_plans = 0
        self.n_failures = 0
        self.threshold = math.inf
        self.expert_transitions: list[dict[str, Any]] = []
        self._recent = np.zeros(self.window, dtype=np.float64)  # ring buffer of uncertainties
        self._n_recent = 0
        self._log_threshold: float | None = None  # adaptive threshold, once initialised
        self._plan_left: np.ndarray | None = None  # (n_envs,) expert steps still promised after this one
        self._plans: dict[int, np.ndarray] = {}  # env -> open-loop plan (H, n_agents), predict_plan only
        self._plan_step: np.ndarray | None = None  # (n_envs,) index into the env's open-loop plan
        self._warned = False
        self._saved_margin: tuple[float, float] | None = None
        self._record_file: TextIO | None = None
        self._executor: concurrent.futures.ThreadPoolExecutor | None = None
        self._running: concurrent.futures.Future[Any] | None = None
        self._rng = np.random.default_rng(seed)

    # ------------------------------------------------------------------ SB3 callback events
    def _on_training_start(self) -> None:
        model: Any = self.model  # a QMIX (not imported: QMIX imports this package)
        if not hasattr(model, "expert_hook"):
            raise TypeError(
                f"ExpertExplorationCallback works with sb3_qmix.QMIX, got {type(model).__name__}. Fix: train a QMIX model."
            )
        if getattr(model, "ensemble", None) is None:
            raise ValueError(
                "ExpertExplorationCallback needs the model's uncertainty, which comes from a mixer ensemble. "
                "Fix: build the model with QMIX(..., ensemble_size=5) (any size >= 2)."
            )
        if model.expert_hook is not None and model.expert_hook != self._expert_hook:
            raise ValueError(
                "The model already has an expert_hook (another ExpertExplorationCallback?). "
                "Fix: use one ExpertExplorationCallback per learn() call."
            )
        model.expert_hook = self._expert_hook
        self._saved_margin = (model.expert_margin, model.expert_margin_gap)
        if self.expert_margin is not None:
            model.expert_margin, model.expert_margin_gap = self.expert_margin, self.margin
        if self.seed is None and model.seed is not None:
            self._rng = np.random.default_rng(model.seed)
        n_envs = model.n_envs
        self._plan_left = np.zeros(n_envs, dtype=np.int64)
        self._plan_step = np.zeros(n_envs, dtype=np.int64)
        self._plans = {}
        if self.planner_timeout is not None:
            self._executor = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="expert-planner")
        if self.record_path is not None:
            self._record_file = open(self.record_path, "a", encoding="utf-8")  # noqa: SIM115 (closed at training end)

    def _on_step(self) -> bool:
        dones = self.locals.get("dones")
        if dones is not None and self._plan_left is not None:
            ended = np.flatnonzero(np.asarray(dones, dtype=bool))
            self._plan_left[ended] = 0  # a plan never outlives its episode
            for env in ended:
                self._plans.pop(int(env), None)
        self.logger.record("expert/query_rate", self.query_rate)
        self.logger.record("expert/n_queries", self.n_queries)
        self.logger.record("expert/n_expert_steps", self.n_expert_steps)
        self.logger.record("expert/failures", self.n_failures)
        for counter in ("cache_hits", "cache_misses"):  # planners with a persistent answer cache (LLMPlanner(cache=))
            value = getattr(self.planner, counter, None)
            if value is not None:
                self.logger.record(f"expert/{counter}", value)
        if math.isfinite(self.threshold):
            self.logger.record("expert/threshold", self.threshold)
        return True

    def _on_training_end(self) -> None:
        model: Any = self.model
        if model.expert_hook == self._expert_hook:
            model.expert_hook = None
        if self._saved_margin is not None:
            model.expert_margin, model.expert_margin_gap = self._saved_margin
            self._saved_margin = None
        model.replay_buffer.pending_expert = None  # a step cut short by another callback is never stored
        if self._record_file is not None:
            self._record_file.close()
            self._record_file = None
        if self._executor is not None:
            self._executor.shutdown(wait=False, cancel_futures=True)
            self._executor, self._running = None, None
        if self.verbose >= 1:
            print(
                f"ExpertExplorationCallback: {self.n_queries} queries in {self.n_steps} env steps "
                f"(rate {self.query_rate:.3f}), {self.n_plans} plans, {self.n_failures} failures"
            )

    # ------------------------------------------------------------------ public
    @property
    def query_rate(self) -> float:
        """Fraction of the env steps seen so far that were handed to the expert."""
        return self.n_queries / self.n_steps if self.n_steps else 0.0

    def state_dict(self) -> dict[str, Any]:
        """What a resumed run needs to go on where this one stopped (JSON-serialisable).

        :return: the counters and the adaptive threshold's state (its log value and the recent
            uncertainties it started from); open plans are not kept, since the envs restart.
        """
        return {
            "n_steps": int(self.n_steps),
            "n_queries": int(self.n_queries),
            "n_expert_steps": int(self.n_expert_steps),
            "n_plans": int(self.n_plans),
            "n_failures": int(self.n_failures),
            "log_threshold": self._log_threshold,
            "recent": self._recent[: min(self._n_recent, self.window)].tolist(),
            "n_recent": int(self._n_recent),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore what :meth:`state_dict` returned (call before ``learn``).

        :param state: a :meth:`state_dict`; missing keys keep their current values.
        """
        for key in ("n_steps", "n_queries", "n_expert_steps", "n_plans", "n_failures"):
            if key in state:
                setattr(self, key, int(state[key]))
        if "log_threshold" in state:
            self._log_threshold = None if state["log_threshold"] is None else float(state["log_threshold"])
        if "recent" in state:
            recent = np.asarray(state["recent"], dtype=np.float64)[-self.window :]
            self._recent[:] = 0.0
            self._recent[: recent.size] = recent
            self._n_recent = int(state.get("n_recent", recent.size))

    def on_expert_step(self, obs: ObsSlice, actions: np.ndarray) -> None:
        """Called for every env step whose joint action the expert chose; records it.

        Override it, or pass ``recorder``, to collect expert data in another format.

        :param obs: that env's observation: ``obs`` ``(n_agents, obs_dim)``, ``state``, ``action_mask``
            ``(n_agents, n_actions)`` (views into the batch: copy what you keep).
        :param actions: the expert's joint action, ``(n_agents,)`` int64.
        """
        if self.record:
            entry: dict[str, Any] = {key: np.array(value, copy=True) for key, value in obs.items()}
            entry.update(actions=actions.copy(), timestep=self.num_timesteps)
            self.expert_transitions.append(entry)
        if self._record_file is not None:
            line = {"obs": np.asarray(obs["obs"]).tolist(), "actions": actions.tolist(), "timestep": self.num_timesteps}
            if "action_mask" in obs:
                line["action_mask"] = np.asarray(obs["action_mask"]).astype(int).tolist()
            self._record_file.write(json.dumps(line) + "\n")
        if self.recorder is not None:
            self.recorder(obs, actions)

    # ------------------------------------------------------------------ the hook QMIX calls
    def _expert_hook(
        self, obs: dict[str, np.ndarray], actions: np.ndarray, uncertainty: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Choose who acts in each env: the agents or the expert.

        :param obs: the batch observation (``obs``, ``state``, ``action_mask`` with a leading ``n_envs`` axis).
        :param actions: ``(n_envs, n_agents)`` the agents' (epsilon-greedy) joint actions.
        :param uncertainty: ``(n_envs,)`` ensemble std of ``Q_tot`` at the greedy joint action.
        :return: the joint actions to execute and the ``(n_envs,)`` bool flags of expert envs.
        """
        n_envs = actions.shape[0]
        if self._plan_left is None or self._plan_left.shape[0] != n_envs:
            self._plan_left = np.zeros(n_envs, dtype=np.int64)
            self._plan_step = np.zeros(n_envs, dtype=np.int64)
            self._plans = {}
        assert self._plan_step is not None
        self.n_steps += n_envs
        uncertainty = np.asarray(uncertainty, dtype=np.float64)
        used = np.zeros(n_envs, dtype=bool)
        model: Any = self.model
        warmup = model.learning_starts if self.warmup_steps is None else self.warmup_steps
        if model.num_timesteps >= warmup:  # (not before: the adaptive threshold starts from the last window)
            self.threshold = self._current_threshold()
        if model.num_timesteps < warmup or not math.isfinite(self.threshold):
            self._remember(uncertainty)
            return actions, used

        # Envs already following a plan stay with the expert, without a new uncertainty check.
        continuing = np.flatnonzero(self._plan_left > 0)
        free = self._plan_left == 0
        crossed = free & (uncertainty > self.threshold)
        self._adapt(int(crossed.sum()), int(free.sum()))
        eligible = crossed.copy()
        if self.query_schedule is not None and eligible.any():
            keep = float(np.clip(self.query_schedule(model._current_progress_remaining), 0.0, 1.0))
            eligible &= self._rng.random(n_envs) < keep
        new = np.flatnonzero(eligible)
        budget = max(int(math.floor(self.max_query_fraction * self.n_steps + 1e-9)) - self.n_queries, 0)
        if continuing.size + new.size > budget:
            dropped = continuing[budget:]
            self._plan_left[dropped] = 0  # the budget is hard: even a promised plan stops
            continuing = continuing[:budget]
            order = np.argsort(-np.asarray(uncertainty)[new], kind="stable")
            new = new[order][: budget - continuing.size]
        if continuing.size == 0 and new.size == 0:
            return actions, used

        self.n_queries += continuing.size + new.size
        self.n_plans += new.size
        chosen = np.concatenate([continuing, new])
        expert_actions, ok = self._expert_actions(obs, continuing, new)  # (len(chosen), n_agents), (len(chosen),)
        executed = actions.copy()
        good = chosen[ok]
        executed[good] = expert_actions[ok]
        used[good] = True
        self.n_expert_steps += int(ok.sum())
        # Plan bookkeeping: a new plan promises plan_horizon - 1 more steps; a failure ends the plan.
        is_new = np.zeros(len(chosen), dtype=bool)
        is_new[continuing.size :] = True
        self._plan_left[chosen[is_new]] = self.plan_horizon - 1
        self._plan_step[chosen[is_new]] = 0
        self._plan_left[chosen[~is_new]] -= 1
        self._plan_step[chosen] += 1
        for env in chosen[~ok]:
            self._plan_left[env] = 0
            self._plans.pop(int(env), None)
        for env in good:
            self.on_expert_step({key: value[env] for key, value in obs.items()}, executed[env])
        return executed, used

    # ------------------------------------------------------------------ internals
    def _remember(self, uncertainty: np.ndarray) -> None:
        values = np.asarray(uncertainty, dtype=np.float64).reshape(-1)[-self.window :]
        start = self._n_recent % self.window
        end = start + values.size
        if end <= self.window:
            self._recent[start:end] = values
        else:
            split = self.window - start
            self._recent[start:] = values[:split]
            self._recent[: end - self.window] = values[split:]
        self._n_recent += values.size

    @property
    def _crossing_rate(self) -> float:
        """Rate ``p`` of threshold crossings among free env steps that yields ``target_query_rate``."""
        # Each new plan hands over plan_horizon steps, so new plans start on a fraction p of the free
        # steps with f = p * H / (1 + p * (H - 1)) for the target fraction f of expert steps.
        f, H = self.target_query_rate, self.plan_horizon
        return f / (H - f * (H - 1))

    def _current_threshold(self) -> float:
        if self.uncertainty_threshold != "adaptive":
            return float(self.uncertainty_threshold)
        if self._log_threshold is None:
            n = min(self._n_recent, self.window)
            if n < min(MIN_ADAPTIVE_SAMPLES, self.window):
                return math.inf  # too few uncertainties seen to place a quantile
            k = min(int(math.floor((1.0 - self._crossing_rate) * n)), n - 1)
            start = float(np.partition(self._recent[:n], k)[k])
            self._log_threshold = math.log(max(start, 1e-12))
        return math.exp(self._log_threshold)

    def _adapt(self, n_crossed: int, n_free: int) -> None:
        """Robbins-Monro step of the adaptive threshold towards the ``1 - p`` quantile (in log units)."""
        if self._log_threshold is not None and n_free:
            self._log_threshold += self.adapt_rate * (n_crossed - self._crossing_rate * n_free)

    def _fail(self, count: int, reason: str) -> None:
        self.n_failures += count
        if not self._warned:
            self._warned = True
            warnings.warn(
                f"ExpertExplorationCallback: the planner failed ({reason}); those envs use the agents' own "
                "actions. Later failures are only counted (n_failures, logged as expert/failures).",
                RuntimeWarning,
                stacklevel=2,
            )

    def _call(self, fn: Callable[..., Any], *args: Any) -> Any:
        """Run a planner call, within ``planner_timeout`` when one is set."""
        if self._executor is None:
            return fn(*args)
        if self._running is not None and not self._running.done():
            raise TimeoutError("the planner is still busy with an earlier call that timed out")
        self._running = self._executor.submit(fn, *args)
        try:
            return self._running.result(timeout=self.planner_timeout)
        except concurrent.futures.TimeoutError:
            raise TimeoutError(f"no answer within planner_timeout={self.planner_timeout} s") from None

    def _ask(self, fn: Callable[..., Any], obs: dict[str, np.ndarray], envs: np.ndarray, *extra: Any) -> Any:
        """Call the planner on the observations of ``envs``; ``None`` (failures counted) if it raises."""
        batch = {key: value[envs] for key, value in obs.items()}
        try:
            out = self._call(fn, batch, *extra)
        except Exception as exc:  # noqa: BLE001 (any planner error falls back to the agents)
            self._fail(envs.size, f"{type(exc).__name__}: {exc}")
            return None
        return out[0] if isinstance(out, tuple) else out

    def _valid(
        self, actions: Any, obs: dict[str, np.ndarray], envs: np.ndarray, shape: tuple[int, ...]
    ) -> tuple[np.ndarray, np.ndarray]:
        """Validate planner output of ``shape``; :return: int64 actions and a per-env ok mask (failures counted)."""
        try:
            arr = np.asarray(actions)
            ok_shape = arr.shape == shape and (np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.floating))
        except Exception:  # noqa: BLE001 (ragged or exotic objects)
            ok_shape = False
        if not ok_shape:
            got = getattr(actions, "shape", type(actions).__name__)
            self._fail(envs.size, f"returned actions of shape {got}, expected {shape}")
            return np.zeros(shape, dtype=np.int64), np.zeros(envs.size, dtype=bool)
        finite = (
            np.isfinite(arr) & (arr == np.round(arr)) if np.issubdtype(arr.dtype, np.floating) else np.ones(arr.shape, bool)
        )
        ints = np.where(finite, arr, -1).astype(np.int64)
        mask = np.asarray(obs["action_mask"])[envs].astype(bool)  # (k, n_agents, n_actions)
        first = ints if ints.ndim == 2 else ints[:, 0]
        ok = self._available(first, mask)
        if ints.ndim == 3:  # a whole plan: only its first step can be checked against today's mask
            ok &= ((ints >= 0) & (ints < mask.shape[-1])).all(axis=(1, 2))
        if not ok.all():
            bad = int(np.flatnonzero(~ok)[0])
            self._fail(
                int((~ok).sum()),
                f"action {first[bad].tolist()} for env {int(envs[bad])} is not available under its action mask",
            )
        return ints, ok

    @staticmethod
    def _available(actions: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """:return: ``(k,)`` True where every agent's action is in range and available."""
        n_actions = mask.shape[-1]
        in_range = (actions >= 0) & (actions < n_actions)
        picked = np.take_along_axis(mask, np.clip(actions, 0, n_actions - 1)[..., None], axis=-1)[..., 0]
        return (in_range & picked).all(axis=-1)

    def _expert_actions(
        self, obs: dict[str, np.ndarray], continuing: np.ndarray, new: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Expert joint actions for ``continuing`` then ``new`` envs, and which of them are valid."""
        assert self._plan_step is not None
        n_agents = np.asarray(obs["action_mask"]).shape[1]
        chosen = np.concatenate([continuing, new])
        actions = np.zeros((chosen.size, n_agents), dtype=np.int64)
        ok = np.zeros(chosen.size, dtype=bool)
        open_loop = self.plan_horizon > 1 and hasattr(self.planner, "predict_plan")
        if not open_loop:  # ask for one step, for every chosen env at once
            fn = self.planner.predict if hasattr(self.planner, "predict") else self.planner
            out = self._ask(fn, obs, chosen)
            if out is not None:
                actions, ok = self._valid(out, obs, chosen, (chosen.size, n_agents))
            return actions, ok
        # Open loop: follow stored plans, ask for new ones.
        mask = np.asarray(obs["action_mask"]).astype(bool)
        for row, env in enumerate(continuing):
            plan = self._plans.get(int(env))
            if plan is not None and self._plan_step[env] < len(plan):
                actions[row] = plan[self._plan_step[env]]
                ok[row] = bool(self._available(actions[row][None], mask[env][None])[0])
        if (~ok[: continuing.size]).any():
            self._fail(int((~ok[: continuing.size]).sum()), "a stored plan's action is not available under the action mask")
        if new.size:
            out = self._ask(self.planner.predict_plan, obs, new, self.plan_horizon)
            if out is not None:
                plans, new_ok = self._valid(out, obs, new, (new.size, self.plan_horizon, n_agents))
                for row, env in enumerate(new):
                    if new_ok[row]:
                        self._plans[int(env)] = plans[row]
                actions[continuing.size :] = plans[:, 0]
                ok[continuing.size :] = new_ok
        return actions, ok
