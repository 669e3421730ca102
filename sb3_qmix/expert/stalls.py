"""Stall rescue: hand an env to the expert once the agents' own steps have left its state unchanged for a while.

A stall is a state the learner's greedy policy cannot leave: on LBF, agents loading beside food
they cannot lift alone while their partners are elsewhere, or walking into a wall. The expert
never stalls, so its demonstrations never show the way out, and nothing in the uncertainty gate
is built to find these states. A rescue hands the stalled env to the expert, whose steps there
carry the margin loss: labels on exactly the states where the learner's greedy action is wrong.
"""

from __future__ import annotations

import numpy as np

from sb3_qmix.expert.validation import check_count


class StallDetector:
    """Per env, counts the agents' steps in a row after which the global state stayed the same.

    Once ``stall_steps`` such steps are counted, the env is rescued: the expert plays its next
    ``stall_steps`` steps (fewer if the episode ends or a call fails). The expert's own steps never
    count as stalled (an expert waiting for a partner is not stuck), and a new episode starts the
    count afresh.

    :param stall_steps: the stall's length that triggers a rescue, and the rescue's length, in
        env steps (0: off).
    """

    def __init__(self, stall_steps: int = 0) -> None:
        check_count("stall_steps", stall_steps, low=0)
        self.stall_steps = int(stall_steps)
        self._prev: np.ndarray | None = None  # (n_envs, state_dim) the state the last step acted in
        self._agents_acted = np.zeros(0, dtype=bool)  # (n_envs,) the agents (not the expert) chose that step
        self._count = np.zeros(0, dtype=np.int64)  # (n_envs,) stalled agent steps in a row
        self._left = np.zeros(0, dtype=np.int64)  # (n_envs,) rescue steps still promised

    @property
    def enabled(self) -> bool:
        """Whether rescues are on (``stall_steps > 0``)."""
        return self.stall_steps > 0

    def reset(self, n_envs: int) -> None:
        """Forget every env's history (training starts, or the number of envs changed)."""
        self._prev = None
        self._agents_acted = np.zeros(n_envs, dtype=bool)
        self._count = np.zeros(n_envs, dtype=np.int64)
        self._left = np.zeros(n_envs, dtype=np.int64)

    def new_episodes(self, envs: np.ndarray) -> None:
        """``envs`` start a new episode: their counts and rescues end, their last state is not compared."""
        self._agents_acted[envs] = False
        self._count[envs] = 0
        self._left[envs] = 0

    def rescues(self, state: np.ndarray, busy: np.ndarray) -> np.ndarray:
        """Update the counts with this step's states and return the envs the expert plays now.

        :param state: ``(n_envs, state_dim)`` the global states the coming step acts in.
        :param busy: ``(n_envs,)`` bool, envs the expert plays anyway this step (the schedules):
            not rescued, and their counts start again.
        :return: the rescued envs, rescues going on first, int64.
        """
        state = np.asarray(state).reshape(len(state), -1)
        if self._count.shape[0] != state.shape[0]:
            self.reset(state.shape[0])
        if self._prev is not None:
            stalled = np.all(state == self._prev, axis=1) & self._agents_acted
            self._count = np.where(stalled, self._count + 1, 0)
        self._prev = state.copy()
        self._count[busy] = 0
        self._left[busy] = 0
        going_on = np.flatnonzero(self._left > 0)
        started = np.flatnonzero((self._left == 0) & (self._count >= self.stall_steps) & ~busy)
        self._left[started] = self.stall_steps
        self._count[started] = 0
        return np.concatenate([going_on, started])

    def acted(self, agents_acted: np.ndarray, rescued: np.ndarray, rescued_ok: np.ndarray) -> None:
        """Record who chose this step's actions, and spend the rescues' steps.

        :param agents_acted: ``(n_envs,)`` bool, the agents' own actions were executed.
        :param rescued: the envs :meth:`rescues` returned (and the budgets kept).
        :param rescued_ok: ``(len(rescued),)`` bool, the expert's call succeeded there (a failure ends the rescue).
        """
        self._agents_acted = np.asarray(agents_acted, dtype=bool).copy()
        self._left[rescued] -= 1
        self._left[rescued[~np.asarray(rescued_ok, dtype=bool)]] = 0

    def cancel(self, envs: np.ndarray) -> None:
        """End the rescues of ``envs`` (a budget cut them)."""
        self._left[envs] = 0
