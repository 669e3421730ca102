"""The uncertainty gate: which envs' uncertainty is high enough to hand them to the expert."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from sb3_qmix.expert.validation import check_fraction

MIN_ADAPTIVE_SAMPLES = 100  # uncertainties seen before an adaptive threshold is trusted


class UncertaintyGate:
    """An absolute threshold, or an adaptive one that hands about ``target_rate`` of free env steps over.

    The adaptive threshold is a running ``1 - p`` quantile of the uncertainties: it starts at the
    quantile of the last ``window`` uncertainties seen (:meth:`remember`) and then follows the
    Robbins-Monro update ``log t += adapt_rate * sqrt(n) * (c / n - p)`` once per vector step, where
    ``c`` of the ``n`` free envs crossed it (:meth:`update`). Scaling the share by ``sqrt(n)`` gives
    the step the noise of one env's step whatever ``n_envs`` (the share's std is
    ``sqrt(p (1 - p) / n)``), so the gate picks as selectively at 1 or 64 envs and follows
    drifting uncertainties faster with more envs. (A sum over envs, ``c - p n``, jumps ``sqrt(n)``
    times further and lets 64 envs pick nearly at random.) ``p`` accounts for plans: each crossing
    hands ``plan_horizon`` steps over.

    :param threshold: ``"adaptive"`` or an absolute float ``>= 0`` in env reward units.
    :param target_rate: fraction of free env steps the adaptive threshold aims to hand over, in ``(0, 1]``.
    :param plan_horizon: steps each crossing hands to the expert.
    :param window: recent uncertainties the adaptive threshold starts from (``>= 10``).
    :param adapt_rate: step size of the update, in log units (``> 0``).
    """

    def __init__(
        self,
        threshold: float | str = "adaptive",
        target_rate: float = 0.2,
        plan_horizon: int = 1,
        window: int = 2_000,
        adapt_rate: float = 0.1,
    ) -> None:
        if isinstance(threshold, str):
            if threshold != "adaptive":
                raise ValueError(f"uncertainty_threshold must be 'adaptive' or a number, got {threshold!r}.")
        elif not (isinstance(threshold, (int, float)) and threshold >= 0):
            raise ValueError(f"uncertainty_threshold must be 'adaptive' or a number >= 0, got {threshold!r}.")
        check_fraction("target_query_rate", target_rate, open_low=True)
        if window < 10:
            raise ValueError(f"window must be >= 10, got {window}.")
        if adapt_rate <= 0:
            raise ValueError(f"adapt_rate must be > 0, got {adapt_rate}.")
        self.threshold = threshold
        self.target_rate = float(target_rate)
        self.plan_horizon = int(plan_horizon)
        self.window = int(window)
        self.adapt_rate = float(adapt_rate)
        self._recent = np.zeros(self.window, dtype=np.float64)  # ring buffer of uncertainties
        self._n_recent = 0
        self._log_threshold: float | None = None  # adaptive threshold, once initialised

    @property
    def crossing_rate(self) -> float:
        """Rate ``p`` of crossings among free env steps that yields ``target_rate`` of expert steps."""
        # Each crossing hands over H steps, so crossings on a fraction p of the free steps give
        # f = p * H / (1 + p * (H - 1)) for the target fraction f of expert steps.
        f, H = self.target_rate, self.plan_horizon
        return f / (H - f * (H - 1))

    def current(self) -> float:
        """:return: the threshold now (``inf`` while an adaptive one has seen too few uncertainties)."""
        if self.threshold != "adaptive":
            return float(self.threshold)
        if self._log_threshold is None:
            n = min(self._n_recent, self.window)
            if n < min(MIN_ADAPTIVE_SAMPLES, self.window):
                return math.inf
            k = min(int(math.floor((1.0 - self.crossing_rate) * n)), n - 1)
            start = float(np.partition(self._recent[:n], k)[k])
            self._log_threshold = math.log(max(start, 1e-12))
        return math.exp(self._log_threshold)

    def remember(self, uncertainty: np.ndarray) -> None:
        """Keep uncertainties to start the adaptive threshold from (the last ``window`` are kept)."""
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

    def update(self, n_crossed: int, n_free: int) -> None:
        """One Robbins-Monro step of the adaptive threshold (see the class docstring)."""
        if self._log_threshold is not None and n_free:
            self._log_threshold += self.adapt_rate * math.sqrt(n_free) * (n_crossed / n_free - self.crossing_rate)

    def state_dict(self) -> dict[str, Any]:
        """:return: the threshold's log value and the recent uncertainties (JSON-serialisable)."""
        return {
            "log_threshold": self._log_threshold,
            "recent": self._recent[: min(self._n_recent, self.window)].tolist(),
            "n_recent": int(self._n_recent),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict` (missing keys keep their values)."""
        if "log_threshold" in state:
            self._log_threshold = None if state["log_threshold"] is None else float(state["log_threshold"])
        if "recent" in state:
            recent = np.asarray(state["recent"], dtype=np.float64)[-self.window :]
            self._recent[:] = 0.0
            self._recent[: recent.size] = recent
            self._n_recent = int(state.get("n_recent", recent.size))
