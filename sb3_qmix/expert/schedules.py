"""Hand-over schedules: the expert plays whole warm-up episodes, and then (JSRL) the first steps of episodes."""

from __future__ import annotations

import numpy as np

from sb3_qmix.expert.validation import check_count, check_fraction

DEFAULT_WARMUP_STEPS = 10_000  # expert-played warm-up when warmup_steps is None (the measured recipe)


class HandOverSchedule:
    """Which envs the expert plays by schedule, drawn per episode.

    - **warm-up**: while the model's step count is below the warm-up length, a fraction
      ``warmup_expert_fraction`` of the episodes is played by the expert (drawn per episode, so
      demonstrations are whole episodes);
    - **jump start** (JSRL, Uchendu et al. 2022): after warm-up the expert plays the first ``h``
      steps of each episode, ``h`` drawn per episode from ``0 .. h_max``, where ``h_max`` falls
      linearly from ``jump_start_steps`` to 0 over the first ``jump_start_fraction`` of training.

    :param warmup_steps: warm-up length in env steps (``None``: see :meth:`warmup_length`).
    :param warmup_expert_fraction: fraction of the warm-up's episodes the expert plays, in ``[0, 1]``.
    :param jump_start_steps: JSRL's largest prefix ``h_max`` (0: off).
    :param jump_start_fraction: fraction of training over which ``h_max`` falls to 0, in ``(0, 1]``.
    """

    def __init__(
        self,
        warmup_steps: int | None = None,
        warmup_expert_fraction: float = 1.0,
        jump_start_steps: int = 0,
        jump_start_fraction: float = 0.5,
    ) -> None:
        if warmup_steps is not None and warmup_steps < 0:
            raise ValueError(f"warmup_steps must be >= 0 or None, got {warmup_steps}.")
        check_fraction("warmup_expert_fraction", warmup_expert_fraction)
        check_count("jump_start_steps", jump_start_steps)
        check_fraction("jump_start_fraction", jump_start_fraction, open_low=True)
        self.warmup_steps = warmup_steps
        self.warmup_expert_fraction = float(warmup_expert_fraction)
        self.jump_start_steps = int(jump_start_steps)
        self.jump_start_fraction = float(jump_start_fraction)
        self.episode_step = np.zeros(0, dtype=np.int64)  # (n_envs,) steps into the current episode
        self.jump_h = np.zeros(0, dtype=np.int64)  # (n_envs,) this episode's jump-start prefix
        self.warmup_expert = np.zeros(0, dtype=bool)  # (n_envs,) this warm-up episode is the expert's

    def warmup_length(self, learning_starts: int, total_timesteps: int) -> int:
        """The warm-up's length in env steps.

        :param learning_starts: the model's ``learning_starts``.
        :param total_timesteps: this ``learn`` call's budget.
        :return: ``warmup_steps``, or (``None``) the larger of ``learning_starts`` and 10,000 steps,
            at most a tenth of ``total_timesteps``.
        """
        if self.warmup_steps is not None:
            return int(self.warmup_steps)
        default = min(DEFAULT_WARMUP_STEPS, total_timesteps // 10) if total_timesteps > 0 else DEFAULT_WARMUP_STEPS
        return max(int(learning_starts), default)

    def reset(self, n_envs: int, rng: np.random.Generator, progress_remaining: float) -> None:
        """Start every env's episode anew."""
        self.episode_step = np.zeros(n_envs, dtype=np.int64)
        self.jump_h = np.zeros(n_envs, dtype=np.int64)
        self.warmup_expert = np.zeros(n_envs, dtype=bool)
        self.new_episodes(np.arange(n_envs), rng, progress_remaining)

    def new_episodes(self, envs: np.ndarray, rng: np.random.Generator, progress_remaining: float) -> None:
        """Per-episode draws for ``envs`` whose episode just started."""
        if envs.size == 0:
            return
        self.episode_step[envs] = 0
        self.warmup_expert[envs] = rng.random(envs.size) < self.warmup_expert_fraction
        h_max = self.jump_start_limit(progress_remaining)
        self.jump_h[envs] = rng.integers(0, h_max + 1, envs.size) if h_max > 0 else 0

    def jump_start_limit(self, progress_remaining: float) -> int:
        """JSRL's current largest prefix ``h_max``: linear from ``jump_start_steps`` to 0."""
        if self.jump_start_steps == 0:
            return 0
        progress = 1.0 - float(progress_remaining)  # 0 -> 1 over training
        return int(round(self.jump_start_steps * max(1.0 - progress / self.jump_start_fraction, 0.0)))

    def forced(self, warming: bool) -> np.ndarray:
        """:return: the envs the expert plays this step by schedule (warm-up or jump-start prefix)."""
        return np.flatnonzero(self.warmup_expert if warming else self.episode_step < self.jump_h)

    def advance(self) -> None:
        """Count one step of every env's episode."""
        self.episode_step += 1
