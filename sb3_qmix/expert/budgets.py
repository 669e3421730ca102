"""Query budgets: a hard rate of gated queries, and caps on all queries by count and by planner time."""

from __future__ import annotations

import math

import numpy as np

from sb3_qmix.expert.validation import check_count, check_fraction


class QueryBudget:
    """The expert's budgets.

    - ``max_query_fraction`` caps the *gated* queries as a rate counted from when the gate opens
      (the end of warm-up; nothing banked during warm-up is spent later);
    - ``max_queries`` and ``max_planner_seconds`` cap every query (warm-up and jump start included)
      and advice, by count and by the planner's wall time, for costly experts such as an LLM.

    :param max_query_fraction: in ``[0, 1]``.
    :param max_queries: ``None`` or an integer ``>= 0``.
    :param max_planner_seconds: ``None`` or ``>= 0``.
    """

    def __init__(
        self, max_query_fraction: float = 0.25, max_queries: int | None = None, max_planner_seconds: float | None = None
    ) -> None:
        check_fraction("max_query_fraction", max_query_fraction)
        check_count("max_queries", max_queries, allow_none=True)
        if max_planner_seconds is not None and max_planner_seconds < 0:
            raise ValueError(f"max_planner_seconds must be >= 0 or None, got {max_planner_seconds}.")
        self.max_query_fraction = float(max_query_fraction)
        self.max_queries = None if max_queries is None else int(max_queries)
        self.max_planner_seconds = max_planner_seconds
        #: (n_steps, n_gated_queries) when the gate opened: the gated budget is a rate from there
        self.origin: tuple[int, int] | None = None

    def open(self, n_steps: int, n_gated: int) -> None:
        """Start the gated rate's count (once)."""
        if self.origin is None:
            self.origin = (int(n_steps), int(n_gated))

    def gated_left(self, n_steps: int, n_gated: int) -> int:
        """:return: gated queries still allowed now (``n_gated <= max_query_fraction * steps since the gate opened``)."""
        assert self.origin is not None
        origin_steps, origin_gated = self.origin
        allowed = math.floor(self.max_query_fraction * (n_steps - origin_steps) + 1e-9)
        return max(allowed - (n_gated - origin_gated), 0)

    def out_of_time(self, planner_seconds: float) -> bool:
        """:return: whether the planner's time budget is spent."""
        return self.max_planner_seconds is not None and planner_seconds >= self.max_planner_seconds

    def queries_left(self, n_asked: int) -> int | None:
        """:return: queries and advice still allowed after ``n_asked`` (``None``: no cap)."""
        return None if self.max_queries is None else max(self.max_queries - n_asked, 0)

    def within_total(
        self, forced: np.ndarray, continuing: np.ndarray, new: np.ndarray, n_asked: int, planner_seconds: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Cut this step's queries to the total caps: plans going on first, then new gated ones, then the schedules.

        :return: the kept ``forced``, ``continuing`` and ``new`` envs.
        """
        if self.out_of_time(planner_seconds):
            empty = np.zeros(0, dtype=np.int64)
            return empty, empty, empty
        left = self.queries_left(n_asked)
        if left is None:
            return forced, continuing, new
        continuing = continuing[:left]
        new = new[: left - continuing.size]
        forced = forced[: left - continuing.size - new.size]
        return forced, continuing, new
