"""Expert exploration: an SB3 callback that lets a planner act where the QMIX ensemble is unsure."""

from __future__ import annotations

import concurrent.futures
import json
import math
import os
import time
import warnings
from collections.abc import Callable
from typing import Any, TextIO

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

ObsSlice = dict[str, np.ndarray]  # one env's observation: obs (n_agents, obs_dim), state, action_mask
Recorder = Callable[[ObsSlice, np.ndarray], None]

MIN_ADAPTIVE_SAMPLES = 100  # uncertainties seen before an adaptive threshold is trusted
DEFAULT_WARMUP_STEPS = 10_000  # expert-played warm-up when warmup_steps is None (the measured recipe)


class ExpertExplorationCallback(BaseCallback):
    """Let an expert planner act while QMIX learns: where the ensemble is unsure, and by schedule.

    At every acting step QMIX computes, per env, the std over its ensemble (``QMIX(...,
    ensemble_size=K)``, ``K >= 2``) of ``Q_tot`` at the greedy joint action. The callback then
    hands envs to the planner in three ways, each optional:

    - **warm-up** (``warmup_expert_fraction``): while the model's ``num_timesteps`` is below
      ``warmup_steps``, that fraction of the episodes is played by the expert instead of by
      uniformly random actions (drawn per episode, so demonstrations are whole episodes);
    - **jump start** (``jump_start_steps``, JSRL, Uchendu et al. 2022): after warm-up the expert
      plays the first ``h`` steps of each episode, ``h`` drawn per episode from
      ``0 .. h_max`` where ``h_max`` falls linearly from ``jump_start_steps`` to 0 over the first
      ``jump_start_fraction`` of training, so the learner takes over from ever earlier states;
    - **the uncertainty gate**: where an env's uncertainty exceeds the threshold, the planner
      chooses its joint action (``plan_horizon`` steps in a row).

    Transitions the expert chose are stored with ``replay_buffer.expert = 1``. While the callback
    trains, QMIX can add DQfD's large-margin loss on them (``expert_margin``, a weight or a
    schedule) and draw a fixed share of every minibatch's transitions from *demonstrations*
    (``expert_batch_share``), whose slots are kept from being overwritten up to
    ``protected_fraction`` of the buffer (Hester et al. 2018). A stored episode (or window of a
    long one) is a demonstration when the expert chose at least ``demo_threshold`` of its steps:
    the warm-up's expert episodes and the jump-start prefixes are, a learner's episode with
    gated expert steps is not (its expert steps still carry the margin loss). The callback installs QMIX's
    ``expert_hook`` when training starts and removes it (and its settings) when training ends;
    evaluation (``model.predict``, e.g. in an ``EvalCallback``) never asks the expert.

    The defaults are the recipe measured in docs/results.md for an expert of A*'s cost (about a
    millisecond a call): the first 10,000 env steps (at most a tenth of the run) played by the expert, the margin loss at
    weight 1, a quarter of every minibatch from expert episodes, and the gate at 20% of the steps.
    For a costly expert (an LLM) bound the planner's time with ``max_planner_seconds`` or lower
    the fractions.

    Budgets: ``max_query_fraction`` caps the *gated* queries as a rate counted from the end of
    warm-up (nothing banked during warm-up is spent later); ``max_queries`` and
    ``max_planner_seconds`` cap every query (warm-up and jump start included) by count and by the
    planner's wall time, for costly experts such as an LLM.

    Counting: a *query* is one env step handed to the expert (``n_queries``, failed ones
    included; ``n_gated_queries``, ``n_warmup_queries`` and ``n_jump_start_queries`` split it by
    cause), ``n_advice`` the advice-only calls (see ``advice_fraction``), ``n_expert_steps`` the
    successful queries, ``n_plans`` the gated plans that started (a
    failed first step starts none), ``n_failures`` the failed queries, ``planner_seconds`` the
    planner's wall time. Rates are over every step this callback has seen (``n_steps``).

    :param planner: a :class:`~sb3_qmix.planners.BasePlanner` or any object whose
        ``predict(observation) -> (actions, state)`` takes the adapter's Dict observation batched over
        envs, or a callable ``observation -> actions``.
    :param uncertainty_threshold: ``"adaptive"`` (default): a running ``1 - p`` quantile of the
        uncertainties, with ``p`` chosen so that about ``target_query_rate`` of the free env steps
        go to the expert whatever the scale of the Q values; or an absolute float in env reward
        units (an absolute 1 on Q values in the hundreds asks the expert at every step: the paper's
        bug). The running quantile starts at the quantile of the last ``window`` uncertainties seen
        when warm-up ends and then follows the Robbins-Monro update
        ``log t += adapt_rate * sqrt(n) * (share of the n free envs with u > t - p)`` once per
        vector step (the same noise at 1 or 64 envs), which tracks uncertainties that grow or
        shrink as the ensemble trains (a fixed window quantile lags behind them).
    :param target_query_rate: fraction of free env steps the adaptive threshold aims to hand to the expert.
    :param max_query_fraction: hard budget of gated queries, counted from the end of warm-up:
        ``n_gated_queries <= max_query_fraction * (steps since warm-up)`` at every step; the most
        uncertain envs go first, plans already running before them.
    :param max_queries: cap on all queries and advice (``None``: none).
    :param max_planner_seconds: cap on the planner's total wall time in seconds (``None``: none).
    :param warmup_steps: length of the warm-up in the model's ``num_timesteps``: no gated queries
        before it ends (``None``: the larger of the model's ``learning_starts``, while the ensemble
        is untrained, and 10,000 steps, at most a tenth of the run).
    :param warmup_expert_fraction: fraction of the warm-up's episodes played by the expert (0: all
        random, as QMIX alone; 1: all expert).
    :param jump_start_steps: JSRL's largest expert prefix ``h_max`` in env steps (0: off).
    :param jump_start_fraction: fraction of training over which ``h_max`` falls to 0.
    :param advice_fraction: after warm-up, the fraction of the steps the agents act in on which the
        planner is also asked for its joint action as *advice*: the agents' actions are executed and
        the expert's is stored as the step's label (``replay_buffer.labels``), which the margin loss
        then teaches (DAgger-style labels on the learner's own states; 0: off).
    :param query_schedule: optional decay of the gate: a function of SB3's progress remaining
        (1 -> 0) giving the probability in [0, 1] that an eligible new gated query is made.
    :param plan_horizon: steps an env stays with the expert once the gate hands it over, without
        a new uncertainty check (per env; it ends early at the episode's end or on a failure).
    :param expert_margin: weight ``lambda`` of QMIX's large-margin loss on expert steps while this
        callback trains: a float, or a function of SB3's progress remaining (1 -> 0), e.g.
        ``LinearSchedule(1.0, 0.0, 0.5)`` to anneal it (``None``: keep the model's ``expert_margin``).
    :param expert_margin_gap: the margin ``l(a_E, a)`` of that loss (DQfD: 0.8), as ``QMIX(expert_margin_gap=)``.
    :param expert_margin_decay: anneal a float ``expert_margin`` linearly to 0 over this fraction of
        training (``None``: constant), the YAML-friendly form of a schedule.
    :param expert_batch_share: fraction of every minibatch's transitions drawn from demonstrations
        (``None``: none reserved, episodes drawn uniformly).
    :param protected_fraction: share of the buffer's slots that demonstrations may hold without
        being overwritten (0: a plain FIFO).
    :param demo_threshold: share of a stored episode's (or window's) steps the expert must have
        chosen for it to count as a demonstration, in ``(0, 1]``.
    :param planner_timeout: seconds a planner call may take (``None``: no limit). A call that takes
        longer counts as a failure; it runs on in a worker thread, and while it does the expert is
        treated as unavailable (failures) rather than queued.
    :param window: number of recent per-env uncertainties the adaptive threshold starts from.
    :param adapt_rate: step size of the adaptive threshold's update, in log units.
    :param record: keep every successful expert step in ``expert_transitions`` (a list of dicts with
        ``obs``, ``state``, ``action_mask``, ``actions``, ``timestep``).
    :param record_path: append every successful expert step to this JSONL file, one object per line
        with ``obs``, ``action_mask``, ``actions`` (lists) and ``timestep``.
    :param recorder: called as ``recorder(obs_env_slice, actions)`` for every successful expert step
        (see :meth:`on_expert_step`), e.g. to build a fine-tuning dataset.
    :param seed: seed of the callback's draws (schedule, warm-up, jump start; ``None``: the model's seed).
    :param verbose: 1 prints a summary when training ends.
    """

    def __init__(
        self,
        planner: Any,
        uncertainty_threshold: float | str = "adaptive",
        target_query_rate: float = 0.2,
        max_query_fraction: float = 0.25,
        max_queries: int | None = None,
        max_planner_seconds: float | None = None,
        warmup_steps: int | None = None,
        warmup_expert_fraction: float = 1.0,
        jump_start_steps: int = 0,
        jump_start_fraction: float = 0.5,
        advice_fraction: float = 0.0,
        query_schedule: Callable[[float], float] | None = None,
        plan_horizon: int = 1,
        expert_margin: float | Callable[[float], float] | None = 1.0,
        expert_margin_gap: float = 0.8,
        expert_margin_decay: float | None = None,
        expert_batch_share: float | None = 0.25,
        protected_fraction: float = 0.25,
        demo_threshold: float = 0.5,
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
        _check_fraction("target_query_rate", target_query_rate, open_low=True)
        _check_fraction("max_query_fraction", max_query_fraction)
        _check_fraction("warmup_expert_fraction", warmup_expert_fraction)
        _check_fraction("jump_start_fraction", jump_start_fraction, open_low=True)
        _check_fraction("protected_fraction", protected_fraction)
        _check_fraction("demo_threshold", demo_threshold, open_low=True)
        _check_fraction("advice_fraction", advice_fraction)
        if expert_batch_share is not None:
            _check_fraction("expert_batch_share", expert_batch_share)
        if max_queries is not None and (int(max_queries) != max_queries or max_queries < 0):
            raise ValueError(f"max_queries must be an integer >= 0 or None, got {max_queries}.")
        if max_planner_seconds is not None and max_planner_seconds < 0:
            raise ValueError(f"max_planner_seconds must be >= 0 or None, got {max_planner_seconds}.")
        if int(plan_horizon) != plan_horizon or plan_horizon < 1:
            raise ValueError(f"plan_horizon must be an integer >= 1, got {plan_horizon}.")
        if int(jump_start_steps) != jump_start_steps or jump_start_steps < 0:
            raise ValueError(f"jump_start_steps must be an integer >= 0, got {jump_start_steps}.")
        if warmup_steps is not None and warmup_steps < 0:
            raise ValueError(f"warmup_steps must be >= 0 or None, got {warmup_steps}.")
        if (isinstance(expert_margin, (int, float)) and expert_margin < 0) or expert_margin_gap < 0:
            raise ValueError(f"expert_margin and expert_margin_gap must be >= 0, got {expert_margin}, {expert_margin_gap}.")
        if expert_margin_decay is not None:
            _check_fraction("expert_margin_decay", expert_margin_decay, open_low=True)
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
        self.max_queries = None if max_queries is None else int(max_queries)
        self.max_planner_seconds = max_planner_seconds
        self.warmup_steps = warmup_steps
        self.warmup_expert_fraction = float(warmup_expert_fraction)
        self.jump_start_steps = int(jump_start_steps)
        self.jump_start_fraction = float(jump_start_fraction)
        self.advice_fraction = float(advice_fraction)
        self.query_schedule = query_schedule
        self.plan_horizon = int(plan_horizon)
        self.expert_margin = expert_margin
        self.expert_margin_gap = float(expert_margin_gap)
        self.expert_margin_decay = expert_margin_decay
        self.expert_batch_share = expert_batch_share
        self.protected_fraction = float(protected_fraction)
        self.demo_threshold = float(demo_threshold)
        self.planner_timeout = planner_timeout
        self.window = int(window)
        self.adapt_rate = float(adapt_rate)
        self.record = record
        self.record_path = record_path
        self.recorder = recorder
        self.seed = seed

        self.n_steps = 0
        self.n_queries = 0
        self.n_gated_queries = 0
        self.n_warmup_queries = 0
        self.n_jump_start_queries = 0
        self.n_advice = 0
        self.n_expert_steps = 0
        self.n_plans = 0
        self.n_failures = 0
        self.planner_seconds = 0.0
        self.threshold = math.inf
        self.expert_transitions: list[dict[str, Any]] = []
        self._recent = np.zeros(self.window, dtype=np.float64)  # ring buffer of uncertainties
        self._n_recent = 0
        self._log_threshold: float | None = None  # adaptive threshold, once initialised
        # (n_steps, n_gated_queries) when warm-up ended: the gated budget is a rate from there.
        self._budget_origin: tuple[int, int] | None = None
        self._plan_left: np.ndarray | None = None  # (n_envs,) gated expert steps still promised after this one
        self._episode_step: np.ndarray | None = None  # (n_envs,) steps into the current episode
        self._jump_h: np.ndarray | None = None  # (n_envs,) this episode's jump-start prefix
        self._warmup_expert: np.ndarray | None = None  # (n_envs,) this warm-up episode is the expert's
        self._warned = False
        self._saved: dict[str, Any] | None = None  # model settings to restore at training end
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
                "ExpertExplorationCallback needs the model's uncertainty, which comes from an ensemble. "
                "Fix: build the model with QMIX(..., ensemble_size=5) (any size >= 2)."
            )
        if model.expert_hook is not None and model.expert_hook != self._expert_hook:
            raise ValueError(
                "The model already has an expert_hook (another ExpertExplorationCallback?). "
                "Fix: use one ExpertExplorationCallback per learn() call."
            )
        model.expert_hook = self._expert_hook
        buffer = model.replay_buffer
        self._saved = dict(
            expert_margin=model.expert_margin,
            expert_margin_gap=model.expert_margin_gap,
            expert_share=getattr(buffer, "expert_share", 0.0),
            protected_fraction=getattr(buffer, "protected_fraction", 0.0),
            demo_threshold=getattr(buffer, "demo_threshold", 0.5),
        )
        model.expert_margin_gap = self.expert_margin_gap
        self._set_margin()
        if self.expert_batch_share is not None:
            buffer.expert_share = self.expert_batch_share
        buffer.protected_fraction = self.protected_fraction
        buffer.set_demo_threshold(self.demo_threshold)
        if self.seed is None and model.seed is not None:
            self._rng = np.random.default_rng(model.seed)
        self._reset_envs(model.n_envs)
        if self.planner_timeout is not None:
            self._executor = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="expert-planner")
        if self.record_path is not None:
            self._record_file = open(self.record_path, "a", encoding="utf-8")  # noqa: SIM115 (closed at training end)

    def _on_step(self) -> bool:
        dones = self.locals.get("dones")
        if dones is not None and self._plan_left is not None:
            self._new_episodes(np.flatnonzero(np.asarray(dones, dtype=bool)))
        self._set_margin()
        self.logger.record("expert/query_rate", self.query_rate)
        self.logger.record("expert/n_queries", self.n_queries)
        self.logger.record("expert/n_expert_steps", self.n_expert_steps)
        self.logger.record("expert/n_advice", self.n_advice)
        self.logger.record("expert/failures", self.n_failures)
        self.logger.record("expert/planner_seconds", self.planner_seconds)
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
        if self._saved is not None:
            model.expert_margin, model.expert_margin_gap = self._saved["expert_margin"], self._saved["expert_margin_gap"]
            model.replay_buffer.expert_share = self._saved["expert_share"]
            model.replay_buffer.protected_fraction = self._saved["protected_fraction"]
            model.replay_buffer.set_demo_threshold(self._saved["demo_threshold"])
            self._saved = None
        model.replay_buffer.discard_pending()  # a step cut short by another callback is never stored
        if self._record_file is not None:
            self._record_file.close()
            self._record_file = None
        if self._executor is not None:
            self._executor.shutdown(wait=False, cancel_futures=True)
            self._executor, self._running = None, None
        if self.verbose >= 1:
            print(
                f"ExpertExplorationCallback: {self.n_queries} queries in {self.n_steps} env steps "
                f"(rate {self.query_rate:.3f}: {self.n_warmup_queries} warm-up, {self.n_jump_start_queries} jump start, "
                f"{self.n_gated_queries} gated in {self.n_plans} plans), {self.n_advice} advice, {self.n_failures} failures, "
                f"{self.planner_seconds:.1f} s in the planner"
            )

    # ------------------------------------------------------------------ public
    @property
    def warmup_length(self) -> int:
        """Env steps of warm-up: ``warmup_steps``, or (``None``) the larger of the model's ``learning_starts``
        and 10,000 steps (at most a tenth of this ``learn`` call's ``total_timesteps``)."""
        if self.warmup_steps is not None:
            return int(self.warmup_steps)
        model: Any = self.model
        total = int(getattr(model, "_total_timesteps", 0) or 0)
        default = min(DEFAULT_WARMUP_STEPS, total // 10) if total > 0 else DEFAULT_WARMUP_STEPS
        return max(int(model.learning_starts), default)

    @property
    def query_rate(self) -> float:
        """Fraction of the env steps seen so far that were handed to the expert."""
        return self.n_queries / self.n_steps if self.n_steps else 0.0

    COUNTERS = (
        "n_steps",
        "n_queries",
        "n_gated_queries",
        "n_warmup_queries",
        "n_jump_start_queries",
        "n_advice",
        "n_expert_steps",
        "n_plans",
        "n_failures",
    )

    def state_dict(self) -> dict[str, Any]:
        """What a resumed run needs to go on where this one stopped (JSON-serialisable).

        :return: the counters, the planner time, the gated budget's origin and the adaptive
            threshold's state (its log value and the recent uncertainties it started from); open
            plans and episode prefixes are not kept, since the envs restart.
        """
        return {
            **{key: int(getattr(self, key)) for key in self.COUNTERS},
            "planner_seconds": float(self.planner_seconds),
            "budget_origin": None if self._budget_origin is None else list(self._budget_origin),
            "log_threshold": self._log_threshold,
            "recent": self._recent[: min(self._n_recent, self.window)].tolist(),
            "n_recent": int(self._n_recent),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore what :meth:`state_dict` returned (call before ``learn``).

        :param state: a :meth:`state_dict`; missing keys keep their current values.
        """
        for key in self.COUNTERS:
            if key in state:
                setattr(self, key, int(state[key]))
        if "planner_seconds" in state:
            self.planner_seconds = float(state["planner_seconds"])
        if state.get("budget_origin") is not None:
            steps, gated = state["budget_origin"]
            self._budget_origin = (int(steps), int(gated))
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
            self._reset_envs(n_envs)
        assert self._plan_left is not None and self._episode_step is not None and self._jump_h is not None
        assert self._warmup_expert is not None
        self.n_steps += n_envs
        uncertainty = np.asarray(uncertainty, dtype=np.float64)
        model: Any = self.model
        warmup = self.warmup_length
        empty = np.zeros(0, dtype=np.int64)
        continuing, new = empty, empty
        if model.num_timesteps < warmup:
            self._remember(uncertainty)  # (the adaptive threshold starts from the last window)
            forced = np.flatnonzero(self._warmup_expert)
            warming = True
        else:
            warming = False
            forced = np.flatnonzero(self._episode_step < self._jump_h)
            self.threshold = self._current_threshold()
            if not math.isfinite(self.threshold):
                self._remember(uncertainty)  # an adaptive threshold still needs samples to start from
            else:
                if self._budget_origin is None:  # the gate opens: its budget accrues from here
                    self._budget_origin = (self.n_steps - n_envs, self.n_gated_queries)
                continuing, new = self._gated(uncertainty, forced)
        self._episode_step += 1
        forced, continuing, new = self._within_total_budget(forced, continuing, new)
        executed, used = actions.copy(), np.zeros(n_envs, dtype=bool)
        chosen = np.concatenate([forced, continuing, new])
        advised = empty if warming else self._advised(n_envs, chosen)
        if chosen.size + advised.size == 0:
            return executed, used

        self.n_queries += chosen.size
        self.n_gated_queries += continuing.size + new.size
        if warming:
            self.n_warmup_queries += forced.size
        else:
            self.n_jump_start_queries += forced.size
        self.n_advice += advised.size
        asked = np.concatenate([chosen, advised])
        expert_actions, ok = self._expert_actions(obs, asked)  # (len(asked), n_agents), (len(asked),)
        if advised.size:  # advice only labels the step: the agents' actions are executed
            labels = np.full(actions.shape, -1, dtype=np.int64)
            labels[advised[ok[chosen.size :]]] = expert_actions[chosen.size :][ok[chosen.size :]]
            model.replay_buffer.pending_labels = labels
        expert_actions, ok = expert_actions[: chosen.size], ok[: chosen.size]
        good = chosen[ok]
        executed[good] = expert_actions[ok]
        used[good] = True
        self.n_expert_steps += int(ok.sum())
        # Gated plans: a new one that started promises plan_horizon - 1 more steps; a failure ends it.
        new_ok = ok[forced.size + continuing.size :]
        self.n_plans += int(new_ok.sum())
        self._plan_left[new[new_ok]] = self.plan_horizon - 1
        self._plan_left[continuing] -= 1
        self._plan_left[chosen[~ok]] = 0
        for env in good:
            self.on_expert_step({key: value[env] for key, value in obs.items()}, executed[env])
        return executed, used

    def _advised(self, n_envs: int, chosen: np.ndarray) -> np.ndarray:
        """Envs the agents act in that get the expert's advice this step (within the total budgets)."""
        if self.advice_fraction == 0.0:
            return np.zeros(0, dtype=np.int64)
        free = np.ones(n_envs, dtype=bool)
        free[chosen] = False
        advised = np.flatnonzero(free & (self._rng.random(n_envs) < self.advice_fraction))
        if self.max_planner_seconds is not None and self.planner_seconds >= self.max_planner_seconds:
            return advised[:0]
        if self.max_queries is not None:
            advised = advised[: max(self.max_queries - self.n_queries - self.n_advice - chosen.size, 0)]
        return advised

    # ------------------------------------------------------------------ internals
    def _reset_envs(self, n_envs: int) -> None:
        self._plan_left = np.zeros(n_envs, dtype=np.int64)
        self._episode_step = np.zeros(n_envs, dtype=np.int64)
        self._jump_h = np.zeros(n_envs, dtype=np.int64)
        self._warmup_expert = np.zeros(n_envs, dtype=bool)
        self._new_episodes(np.arange(n_envs))

    def _new_episodes(self, envs: np.ndarray) -> None:
        """Per-episode draws for ``envs`` whose episode just started."""
        assert self._plan_left is not None and self._episode_step is not None
        assert self._jump_h is not None and self._warmup_expert is not None
        if envs.size == 0:
            return
        self._plan_left[envs] = 0  # a plan never outlives its episode
        self._episode_step[envs] = 0
        self._warmup_expert[envs] = self._rng.random(envs.size) < self.warmup_expert_fraction
        h_max = self._jump_start_limit()
        self._jump_h[envs] = self._rng.integers(0, h_max + 1, envs.size) if h_max > 0 else 0

    def _jump_start_limit(self) -> int:
        """JSRL's current largest prefix ``h_max``: linear from ``jump_start_steps`` to 0."""
        if self.jump_start_steps == 0 or self.model is None:
            return 0
        progress = 1.0 - float(self.model._current_progress_remaining)  # 0 -> 1 over training
        return int(round(self.jump_start_steps * max(1.0 - progress / self.jump_start_fraction, 0.0)))

    def _set_margin(self) -> None:
        if self.expert_margin is None or self.model is None:
            return
        model: Any = self.model
        remaining = float(getattr(model, "_current_progress_remaining", 1.0))
        if callable(self.expert_margin):
            weight = float(self.expert_margin(remaining))
        else:
            weight = float(self.expert_margin)
            if self.expert_margin_decay is not None:
                weight *= max(1.0 - (1.0 - remaining) / self.expert_margin_decay, 0.0)
        model.expert_margin = max(weight, 0.0)

    def _gated(self, uncertainty: np.ndarray, forced: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Envs the gate hands to the expert: plans going on, then new crossings, within the rate budget."""
        assert self._plan_left is not None and self._budget_origin is not None
        n_envs = uncertainty.shape[0]
        not_forced = np.ones(n_envs, dtype=bool)
        not_forced[forced] = False
        continuing = np.flatnonzero((self._plan_left > 0) & not_forced)
        free = (self._plan_left == 0) & not_forced
        crossed = free & (uncertainty > self.threshold)
        self._adapt(int(crossed.sum()), int(free.sum()))
        eligible = crossed.copy()
        if self.query_schedule is not None and eligible.any():
            model: Any = self.model
            keep = float(np.clip(self.query_schedule(model._current_progress_remaining), 0.0, 1.0))
            eligible &= self._rng.random(n_envs) < keep
        new = np.flatnonzero(eligible)
        origin_steps, origin_gated = self._budget_origin
        allowed = math.floor(self.max_query_fraction * (self.n_steps - origin_steps) + 1e-9)
        budget = max(allowed - (self.n_gated_queries - origin_gated), 0)
        if continuing.size + new.size > budget:
            self._plan_left[continuing[budget:]] = 0  # the budget is hard: even a promised plan stops
            continuing = continuing[:budget]
            order = np.argsort(-uncertainty[new], kind="stable")
            new = new[order][: budget - continuing.size]
        return continuing, new

    def _within_total_budget(
        self, forced: np.ndarray, continuing: np.ndarray, new: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Apply ``max_queries`` and ``max_planner_seconds`` (gated envs first, then the schedules)."""
        if self.max_planner_seconds is not None and self.planner_seconds >= self.max_planner_seconds:
            empty = np.zeros(0, dtype=np.int64)
            return empty, empty, empty
        if self.max_queries is None:
            return forced, continuing, new
        left = max(self.max_queries - self.n_queries - self.n_advice, 0)
        assert self._plan_left is not None
        self._plan_left[continuing[left:]] = 0  # a plan cut by the budget ends: it never resumes later
        continuing = continuing[:left]
        new = new[: left - continuing.size]
        forced = forced[: left - continuing.size - new.size]
        return forced, continuing, new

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
        """Robbins-Monro step of the adaptive threshold towards the ``1 - p`` quantile (in log units).

        One step per vector step on the *share* ``c / n`` of the ``n`` free envs that crossed,
        scaled by ``sqrt(n)``: the step's noise (the share's std is ``sqrt(p (1 - p) / n)``) is then
        that of one env's step whatever ``n_envs``, so the gate picks as selectively at 1 or 64
        envs, while it follows drifting uncertainties faster with more envs. (A sum over envs,
        ``c - p n``, jumps ``sqrt(n)`` times further and lets a batch of 64 envs pick nearly at random.)
        """
        if self._log_threshold is not None and n_free:
            self._log_threshold += self.adapt_rate * math.sqrt(n_free) * (n_crossed / n_free - self._crossing_rate)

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

    def _expert_actions(self, obs: dict[str, np.ndarray], envs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Ask the planner once for ``envs``; :return: int64 actions and which of them are valid (failures counted)."""
        n_agents = np.asarray(obs["action_mask"]).shape[1]
        shape = (envs.size, n_agents)
        fail = np.zeros(shape, dtype=np.int64), np.zeros(envs.size, dtype=bool)
        fn = self.planner.predict if hasattr(self.planner, "predict") else self.planner
        batch = {key: value[envs] for key, value in obs.items()}
        start = time.perf_counter()
        try:
            out = self._call(fn, batch)
        except Exception as exc:  # noqa: BLE001 (any planner error falls back to the agents)
            self._fail(envs.size, f"{type(exc).__name__}: {exc}")
            return fail
        finally:
            self.planner_seconds += time.perf_counter() - start
        out = out[0] if isinstance(out, tuple) else out
        try:
            arr = np.asarray(out)
            ok_shape = arr.shape == shape and (np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.floating))
        except Exception:  # noqa: BLE001 (ragged or exotic objects)
            ok_shape = False
        if not ok_shape:
            self._fail(envs.size, f"returned actions of shape {getattr(out, 'shape', type(out).__name__)}, expected {shape}")
            return fail
        if np.issubdtype(arr.dtype, np.floating):
            arr = np.where(np.isfinite(arr) & (arr == np.round(arr)), arr, -1)
        ints = arr.astype(np.int64)
        ok = available_actions(ints, np.asarray(obs["action_mask"])[envs].astype(bool))
        if not ok.all():
            bad = int(np.flatnonzero(~ok)[0])
            reason = f"action {ints[bad].tolist()} for env {int(envs[bad])} is not available under its action mask"
            self._fail(int((~ok).sum()), reason)
        return ints, ok


def available_actions(actions: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """:return: ``(k,)`` True where every agent's action of ``actions (k, n_agents)`` is in range and available
    under ``mask (k, n_agents, n_actions)``."""
    n_actions = mask.shape[-1]
    in_range = (actions >= 0) & (actions < n_actions)
    picked = np.take_along_axis(mask, np.clip(actions, 0, n_actions - 1)[..., None], axis=-1)[..., 0]
    return (in_range & picked.astype(bool)).all(axis=-1)


def _check_fraction(name: str, value: float, open_low: bool = False) -> None:
    low_ok = value > 0.0 if open_low else value >= 0.0
    if not (low_ok and value <= 1.0):
        raise ValueError(f"{name} must be in {'(0' if open_low else '[0'}, 1], got {value}.")
