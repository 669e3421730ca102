"""The expert-exploration callback: lets a planner act where the QMIX ensemble is unsure, and by schedule."""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

from sb3_qmix.deprecation import UNSET, renamed
from sb3_qmix.expert.budgets import QueryBudget
from sb3_qmix.expert.demonstrations import DemonstrationSettings, advice_labels
from sb3_qmix.expert.gate import UncertaintyGate
from sb3_qmix.expert.planner_calls import PlannerCaller
from sb3_qmix.expert.recording import ExpertStepRecorder, ObsSlice, Recorder
from sb3_qmix.expert.schedules import HandOverSchedule
from sb3_qmix.expert.stalls import StallDetector
from sb3_qmix.expert.validation import check_count, check_fraction

GATE_SIGNALS = ("ensemble_std", "action_gap", "random")


class ExpertExplorationCallback(BaseCallback):
    """Let an expert planner act while QMIX learns: where the ensemble is unsure, and by schedule.

    It composes the pieces of :mod:`sb3_qmix.expert`: the hand-over schedules
    (:class:`~sb3_qmix.expert.schedules.HandOverSchedule`), the uncertainty gate
    (:class:`~sb3_qmix.expert.gate.UncertaintyGate`), the budgets
    (:class:`~sb3_qmix.expert.budgets.QueryBudget`), the planner calls
    (:class:`~sb3_qmix.expert.planner_calls.PlannerCaller`), DQfD's settings
    (:class:`~sb3_qmix.expert.demonstrations.DemonstrationSettings`) and the recorder
    (:class:`~sb3_qmix.expert.recording.ExpertStepRecorder`).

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
      chooses its joint action (``plan_horizon`` steps in a row);
    - **stall rescue** (``stall_steps``, off by default): where the agents' own steps have left the
      env's global state unchanged ``stall_steps`` times in a row, the expert plays the next
      ``stall_steps`` steps (:class:`~sb3_qmix.expert.stalls.StallDetector`), so that its
      labels reach the states the learner's greedy policy cannot leave.

    Transitions the expert chose are stored with ``replay_buffer.expert = 1``. While the callback
    trains, QMIX can add DQfD's large-margin loss on them (``margin_loss_weight``, a weight or a
    schedule) and draw a fixed share of every minibatch's transitions from *demonstrations*
    (``expert_batch_share``), whose slots are kept from being overwritten up to
    ``protected_fraction`` of the buffer (Hester et al. 2018). A stored episode (or window of a
    long one) is a demonstration when the expert chose at least ``demo_threshold`` of its steps:
    the warm-up's expert episodes and the jump-start prefixes are, a learner's episode with
    gated expert steps is not (its expert steps still carry the margin loss). The callback
    installs QMIX's ``expert_hook`` when training starts and removes it (and its settings) when training ends;
    evaluation (``model.predict``, e.g. in an ``EvalCallback``) never asks the expert.

    The defaults are the recipe of :doc:`/guide/expert`, chosen for a cheap expert such as A*:
    the first 10,000 env steps (at most a tenth of the run) played by the expert, the margin loss
    at weight 1, a quarter of every minibatch's transitions from demonstrations, and the gate at
    20% of the steps. For a costly expert (an LLM) bound the planner's time with
    ``max_planner_seconds`` or lower the fractions.

    Budgets: ``max_query_fraction`` caps the *gated* queries as a rate counted from the end of
    warm-up (nothing banked during warm-up is spent later); ``max_queries`` and
    ``max_planner_seconds`` cap every query (warm-up and jump start included) by count and by the
    planner's wall time, for costly experts such as an LLM.

    Counting: a *query* is one env step handed to the expert (``n_queries``, failed ones
    included; ``n_gated_queries``, ``n_warmup_queries``, ``n_jump_start_queries`` and
    ``n_stall_queries`` split it by cause), ``n_advice`` the advice-only calls (see
    ``advice_fraction``), ``n_expert_steps`` the successful queries, ``n_plans`` the gated plans
    that started (a failed first step starts none), ``n_failures`` the failed queries,
    ``planner_seconds`` the planner's wall time. Rates are over every step this callback has seen (``n_steps``).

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
    :param gate_signal: what the gate reads: ``"ensemble_std"`` (the ensemble's std of ``Q_tot`` at
        the greedy joint action; needs ``QMIX(ensemble_size>=2)``) or ``"action_gap"`` (``1 / gap``
        of the learner's nearest tie between an agent's two best actions, in env reward units; no
        ensemble needed). On LBF the action gap finds the states where the expert pays (ROC-AUC
        0.80-0.84 against 0.53-0.56 for the ensembles, one seed: :doc:`/guide/expert`), but in a
        full 5-seed run at 5% of the steps it did worse than a random choice, so the default stays
        the ensemble (docs/results.md, "Query efficiency on LBF"). ``"random"``: a control, the
        same gate and budget handed to steps drawn uniformly at random (a fresh uniform score per
        env step, so the adaptive threshold picks ``target_query_rate`` of the free steps blindly).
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
    :param margin_loss_weight: weight ``lambda`` of QMIX's large-margin loss on expert steps while this
        callback trains: a float, or a function of SB3's progress remaining (1 -> 0), e.g.
        ``LinearSchedule(1.0, 0.0, 0.5)`` to anneal it (``None``: keep the model's ``margin_loss_weight``).
    :param margin: the margin ``l(a_E, a)`` of that loss (DQfD: 0.8), as ``QMIX(margin=)``.
    :param margin_loss_decay: anneal a float ``margin_loss_weight`` linearly to 0 over this fraction of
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
    :param label_ties: ask the planner for its ties too (``predict_with_ties``: the grid planners'
        moves as short as the planned one) and store them with the step's label, so the margin
        loss teaches the set of equally good actions instead of the one its tie-break picked
        (:func:`~sb3_qmix.qmix.margin.large_margin_loss`).
    :param stall_steps: after warm-up, hand an env to the expert for ``stall_steps`` steps once the
        agents' own steps have left its global state (``observation["state"]``) unchanged that many
        times in a row (0: off). Rescues count in ``n_stall_queries`` and within ``max_queries`` and
        ``max_planner_seconds``, not within the gate's ``max_query_fraction``. On an env whose state
        always moves (simple_spread's velocities) it never fires.
    :param expert_margin: deprecated name of ``margin_loss_weight``.
    :param expert_margin_gap: deprecated name of ``margin``.
    :param expert_margin_decay: deprecated name of ``margin_loss_decay``.
    """

    COUNTERS = (
        "n_steps",
        "n_queries",
        "n_gated_queries",
        "n_warmup_queries",
        "n_jump_start_queries",
        "n_stall_queries",
        "n_advice",
        "n_expert_steps",
        "n_plans",
        "n_failures",
    )

    def __init__(
        self,
        planner: Any,
        uncertainty_threshold: float | str = "adaptive",
        gate_signal: str = "ensemble_std",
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
        margin_loss_weight: float | Callable[[float], float] | None = 1.0,
        margin: float = 0.8,
        margin_loss_decay: float | None = None,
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
        label_ties: bool = False,
        stall_steps: int = 0,
        expert_margin: Any = UNSET,
        expert_margin_gap: Any = UNSET,
        expert_margin_decay: Any = UNSET,
    ) -> None:
        super().__init__(verbose)
        check_count("plan_horizon", plan_horizon, low=1)
        if gate_signal not in GATE_SIGNALS:
            raise ValueError(
                f"gate_signal must be one of {GATE_SIGNALS}, got {gate_signal!r}. Fix: 'ensemble_std' (the default, "
                "needs QMIX(ensemble_size>=2)), 'action_gap' (the learner's own near-ties, no ensemble) or 'random' "
                "(a control: the same budget on steps drawn at random)."
            )
        self.gate_signal = gate_signal
        self._saved_signal = "ensemble_std"
        check_fraction("advice_fraction", advice_fraction)
        self.caller = PlannerCaller(planner, planner_timeout, ties=label_ties)
        self.label_ties = bool(label_ties)
        self.gate = UncertaintyGate(uncertainty_threshold, target_query_rate, int(plan_horizon), window, adapt_rate)
        self.budget = QueryBudget(max_query_fraction, max_queries, max_planner_seconds)
        self.schedule = HandOverSchedule(warmup_steps, warmup_expert_fraction, jump_start_steps, jump_start_fraction)
        self.stalls = StallDetector(stall_steps)
        margin_loss_weight = renamed(expert_margin, "expert_margin", margin_loss_weight, "margin_loss_weight")
        margin = renamed(expert_margin_gap, "expert_margin_gap", margin, "margin")
        margin_loss_decay = renamed(expert_margin_decay, "expert_margin_decay", margin_loss_decay, "margin_loss_decay")
        self.demonstrations = DemonstrationSettings(
            margin_loss_weight, margin, margin_loss_decay, expert_batch_share, protected_fraction, demo_threshold
        )
        self.recorder = ExpertStepRecorder(record, record_path, recorder)
        self.planner = planner
        self.advice_fraction = float(advice_fraction)
        self.query_schedule = query_schedule
        self.plan_horizon = int(plan_horizon)
        self.seed = seed

        self.n_steps = 0
        self.n_queries = 0
        self.n_gated_queries = 0
        self.n_warmup_queries = 0
        self.n_jump_start_queries = 0
        self.n_stall_queries = 0
        self.n_advice = 0
        self.n_expert_steps = 0
        self.n_plans = 0
        self.threshold = math.inf
        self._plan_left: np.ndarray | None = None  # (n_envs,) gated expert steps still promised after this one
        self._rng = np.random.default_rng(seed)
        # The random gate's own stream, so that the other draws (advice, schedules) are the same as in a gated arm.
        self._gate_rng = np.random.default_rng(None if seed is None else [seed, 1])

    # ------------------------------------------------------------------ read-only views of the parts
    @property
    def n_failures(self) -> int:
        """Failed queries (the planner raised, timed out, or returned unusable actions)."""
        return self.caller.n_failures

    @n_failures.setter
    def n_failures(self, value: int) -> None:
        self.caller.n_failures = int(value)

    @property
    def planner_seconds(self) -> float:
        """The planner's total wall time."""
        return self.caller.seconds

    @planner_seconds.setter
    def planner_seconds(self, value: float) -> None:
        self.caller.seconds = float(value)

    @property
    def uncertainty_threshold(self) -> float | str:
        """``"adaptive"`` or the absolute threshold."""
        return self.gate.threshold

    @property
    def target_query_rate(self) -> float:
        """Fraction of free env steps the adaptive threshold aims to hand to the expert."""
        return self.gate.target_rate

    @property
    def expert_transitions(self) -> list[dict[str, Any]]:
        """The recorded expert steps (with ``record=True``)."""
        return self.recorder.transitions

    # ------------------------------------------------------------------ SB3 callback events
    def _on_training_start(self) -> None:
        model: Any = self.model  # a QMIX (not imported: QMIX imports this package)
        if not hasattr(model, "expert_hook"):
            raise TypeError(
                f"ExpertExplorationCallback works with sb3_qmix.QMIX, got {type(model).__name__}. Fix: train a QMIX model."
            )
        if self.gate_signal == "ensemble_std" and getattr(model, "ensemble", None) is None:
            raise ValueError(
                "ExpertExplorationCallback needs the model's uncertainty, which comes from an ensemble. "
                "Fix: build the model with QMIX(..., ensemble_size=5) (any size >= 2), or gate on the learner's "
                "own near-ties with ExpertExplorationCallback(..., gate_signal='action_gap')."
            )
        if model.expert_hook is not None and model.expert_hook != self._expert_hook:
            raise ValueError(
                "The model already has an expert_hook (another ExpertExplorationCallback?). "
                "Fix: use one ExpertExplorationCallback per learn() call."
            )
        model.expert_hook = self._expert_hook
        self._saved_signal = getattr(model, "gate_signal", "ensemble_std")
        model.gate_signal = self.gate_signal
        self.demonstrations.install(model)
        if self.seed is None and model.seed is not None:
            self._rng = np.random.default_rng(model.seed)
            self._gate_rng = np.random.default_rng([model.seed, 1])
        self._reset_envs(model.n_envs)
        self.caller.start()
        self.recorder.open()

    def _on_step(self) -> bool:
        dones = self.locals.get("dones")
        if dones is not None and self._plan_left is not None:
            self._new_episodes(np.flatnonzero(np.asarray(dones, dtype=bool)))
        self.demonstrations.update_margin(self.model)
        self.logger.record("expert/query_rate", self.query_rate)
        self.logger.record("expert/n_queries", self.n_queries)
        self.logger.record("expert/n_expert_steps", self.n_expert_steps)
        self.logger.record("expert/n_advice", self.n_advice)
        if self.stalls.enabled:
            self.logger.record("expert/n_stall_queries", self.n_stall_queries)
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
            model.gate_signal = self._saved_signal
        self.demonstrations.restore(model)
        model.replay_buffer.discard_pending()  # a step cut short by another callback is never stored
        self.recorder.close()
        self.caller.close()
        if self.verbose >= 1:
            print(
                f"ExpertExplorationCallback: {self.n_queries} queries in {self.n_steps} env steps "
                f"(rate {self.query_rate:.3f}: {self.n_warmup_queries} warm-up, {self.n_jump_start_queries} jump start, "
                f"{self.n_gated_queries} gated in {self.n_plans} plans, {self.n_stall_queries} stall rescues), "
                f"{self.n_advice} advice, {self.n_failures} failures, "
                f"{self.planner_seconds:.1f} s in the planner"
            )

    # ------------------------------------------------------------------ public
    @property
    def warmup_length(self) -> int:
        """Env steps of warm-up: ``warmup_steps``, or (``None``) the larger of the model's ``learning_starts``
        and 10,000 steps (at most a tenth of this ``learn`` call's ``total_timesteps``)."""
        model: Any = getattr(self, "model", None)  # (set by init_callback)
        total = int(getattr(model, "_total_timesteps", 0) or 0) if model is not None else 0
        learning_starts = int(model.learning_starts) if model is not None else 0
        return self.schedule.warmup_length(learning_starts, total)

    @property
    def query_rate(self) -> float:
        """Fraction of the env steps seen so far that were handed to the expert."""
        return self.n_queries / self.n_steps if self.n_steps else 0.0

    def state_dict(self) -> dict[str, Any]:
        """What a resumed run needs to go on where this one stopped (JSON-serialisable).

        :return: the counters, the planner time, the gated budget's origin and the adaptive
            threshold's state (its log value and the recent uncertainties it started from); open
            plans and episode prefixes are not kept, since the envs restart.
        """
        return {
            **{key: int(getattr(self, key)) for key in self.COUNTERS},
            "planner_seconds": float(self.planner_seconds),
            "budget_origin": None if self.budget.origin is None else list(self.budget.origin),
            **self.gate.state_dict(),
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
            self.budget.origin = (int(steps), int(gated))
        self.gate.load_state_dict(state)

    def on_expert_step(self, obs: ObsSlice, actions: np.ndarray) -> None:
        """Called for every env step whose joint action the expert chose; records it.

        Override it, or pass ``recorder``, to collect expert data in another format.

        :param obs: that env's observation: ``obs`` ``(n_agents, obs_dim)``, ``state``, ``action_mask``
            ``(n_agents, n_actions)`` (views into the batch: copy what you keep).
        :param actions: the expert's joint action, ``(n_agents,)`` int64.
        """
        self.recorder(obs, actions, self.num_timesteps)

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
        assert self._plan_left is not None
        self.n_steps += n_envs
        if self.gate_signal == "random":
            uncertainty = self._gate_rng.random(n_envs)
        uncertainty = np.asarray(uncertainty, dtype=np.float64)
        model: Any = self.model
        empty = np.zeros(0, dtype=np.int64)
        continuing, new = empty, empty
        warming = model.num_timesteps < self.warmup_length
        forced = self.schedule.forced(warming)
        rescued = self._rescued(obs, forced, warming)
        if warming:
            self.gate.remember(uncertainty)  # (the adaptive threshold starts from the last window)
        else:
            self.threshold = self.gate.current()
            if not math.isfinite(self.threshold):
                self.gate.remember(uncertainty)  # an adaptive threshold still needs samples to start from
            else:
                self.budget.open(self.n_steps - n_envs, self.n_gated_queries)  # the gate's budget accrues from here
                continuing, new = self._gated(uncertainty, np.concatenate([forced, rescued]))
        self.schedule.advance()
        forced, rescued, continuing, new = self._within_total_budget(forced, rescued, continuing, new)
        executed, used = actions.copy(), np.zeros(n_envs, dtype=bool)
        chosen = np.concatenate([forced, rescued, continuing, new])
        advised = empty if warming else self._advised(n_envs, chosen)
        if chosen.size + advised.size == 0:
            self.stalls.acted(~used, rescued, np.zeros(0, dtype=bool))
            return executed, used

        self.n_queries += chosen.size
        self.n_gated_queries += continuing.size + new.size
        self.n_stall_queries += rescued.size
        if warming:
            self.n_warmup_queries += forced.size
        else:
            self.n_jump_start_queries += forced.size
        self.n_advice += advised.size
        asked = np.concatenate([chosen, advised])
        expert_actions, ok, ties = self.caller.ask(obs, asked)  # (k, n_agents), (k,), (k, n_agents, n_actions)
        if advised.size:  # advice only labels the step: the agents' actions are executed
            k = chosen.size
            model.replay_buffer.pending_labels = advice_labels(actions.shape, advised, expert_actions[k:], ok[k:])
        if ties is not None:  # (all False on failed rows, where the label is not the expert's)
            pending_ties = np.zeros((*actions.shape, ties.shape[-1]), dtype=bool)
            pending_ties[asked] = ties
            model.replay_buffer.pending_ties = pending_ties
        expert_actions, ok = expert_actions[: chosen.size], ok[: chosen.size]
        good = chosen[ok]
        executed[good] = expert_actions[ok]
        used[good] = True
        self.n_expert_steps += int(ok.sum())
        self.stalls.acted(~used, rescued, ok[forced.size : forced.size + rescued.size])
        # Gated plans: a new one that started promises plan_horizon - 1 more steps; a failure ends it.
        new_ok = ok[forced.size + rescued.size + continuing.size :]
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
        if self.budget.out_of_time(self.planner_seconds):
            return advised[:0]
        left = self.budget.queries_left(self.n_queries + self.n_advice + chosen.size)
        return advised if left is None else advised[:left]

    # ------------------------------------------------------------------ internals
    def _reset_envs(self, n_envs: int) -> None:
        self._plan_left = np.zeros(n_envs, dtype=np.int64)
        self.schedule.reset(n_envs, self._rng, self._progress_remaining())
        self.stalls.reset(n_envs)

    def _new_episodes(self, envs: np.ndarray) -> None:
        """Per-episode draws for ``envs`` whose episode just started; a plan never outlives its episode."""
        assert self._plan_left is not None
        if envs.size == 0:
            return
        self._plan_left[envs] = 0
        self.schedule.new_episodes(envs, self._rng, self._progress_remaining())
        self.stalls.new_episodes(envs)

    def _progress_remaining(self) -> float:
        return float(getattr(getattr(self, "model", None), "_current_progress_remaining", 1.0))

    def _rescued(self, obs: dict[str, np.ndarray], forced: np.ndarray, warming: bool) -> np.ndarray:
        """Envs the stall rescue hands to the expert this step (none while warming up, or when it is off)."""
        if not self.stalls.enabled:
            return np.zeros(0, dtype=np.int64)
        busy = np.full(len(obs["state"]), warming)  # warming up: no env is rescued, and no count runs
        busy[forced] = True
        return self.stalls.rescues(obs["state"], busy)

    def _gated(self, uncertainty: np.ndarray, forced: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Envs the gate hands to the expert: plans going on, then new crossings, within the rate budget."""
        assert self._plan_left is not None
        n_envs = uncertainty.shape[0]
        not_forced = np.ones(n_envs, dtype=bool)
        not_forced[forced] = False
        continuing = np.flatnonzero((self._plan_left > 0) & not_forced)
        free = (self._plan_left == 0) & not_forced
        crossed = free & (uncertainty > self.threshold)
        self.gate.update(int(crossed.sum()), int(free.sum()))
        eligible = crossed.copy()
        if self.query_schedule is not None and eligible.any():
            keep = float(np.clip(self.query_schedule(self._progress_remaining()), 0.0, 1.0))
            eligible &= self._rng.random(n_envs) < keep
        new = np.flatnonzero(eligible)
        budget = self.budget.gated_left(self.n_steps, self.n_gated_queries)
        if continuing.size + new.size > budget:
            self._plan_left[continuing[budget:]] = 0  # the budget is hard: even a promised plan stops
            continuing = continuing[:budget]
            order = np.argsort(-uncertainty[new], kind="stable")
            new = new[order][: budget - continuing.size]
        return continuing, new

    def _within_total_budget(
        self, forced: np.ndarray, rescued: np.ndarray, continuing: np.ndarray, new: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Apply ``max_queries`` and ``max_planner_seconds``; a plan or rescue cut there ends (it never resumes later).

        Rescues are cut after the gate's plans and before the schedules.
        """
        assert self._plan_left is not None
        unplanned = np.concatenate([rescued, forced])
        kept_unplanned, continuing_kept, new_kept = self.budget.within_total(
            unplanned, continuing, new, self.n_queries + self.n_advice, self.planner_seconds
        )
        self._plan_left[np.setdiff1d(continuing, continuing_kept)] = 0
        rescued_kept = kept_unplanned[: min(rescued.size, kept_unplanned.size)]
        self.stalls.cancel(rescued[rescued_kept.size :])
        return kept_unplanned[rescued_kept.size :], rescued_kept, continuing_kept, new_kept
