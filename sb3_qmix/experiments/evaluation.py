"""The evaluation curve of a run: an SB3 callback writing CSV rows and logger (TensorBoard) scalars.

Each row of ``eval.csv``:

==============  ==========================================================================
timesteps       env steps trained when evaluated (``model.num_timesteps``)
mean_return     mean team return of the greedy policy over ``n_eval_episodes`` episodes
std_return      their standard deviation
query_rate      fraction of the env steps so far handed to the expert (0 without one)
n_queries       env steps handed to the expert so far
wall_time       seconds since the run started (evaluation included; summed over restarts)
train_time      ``wall_time`` without the time spent evaluating
==============  ==========================================================================
"""

from __future__ import annotations

import csv
import os
import time
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.logger import HumanOutputFormat
from stable_baselines3.common.vec_env import VecEnv

CSV_COLUMNS = ("timesteps", "mean_return", "std_return", "query_rate", "n_queries", "wall_time", "train_time")


def mean_return(policy: Any, env: VecEnv, n_eval_episodes: int, deterministic: bool = True) -> tuple[float, float]:
    """SB3's ``evaluate_policy``: mean and std of the team return over ``n_eval_episodes`` episodes.

    :param policy: anything with SB3's ``predict`` (a model, a planner,
        :class:`~sb3_qmix.experiments.rendering.UncertaintyGatedPolicy`).
    :param env: the VecEnv.
    :param n_eval_episodes: episodes.
    :param deterministic: greedy actions.
    :return: mean and standard deviation.
    """
    mean, std = evaluate_policy(policy, env, n_eval_episodes=n_eval_episodes, deterministic=deterministic, warn=False)
    return float(mean), float(std)  # type: ignore[arg-type]  # (lists only with return_episode_rewards=True)


def read_curve(path: str | os.PathLike[str]) -> list[dict[str, float]]:
    """Read an ``eval.csv``.

    :param path: the file.
    :return: its rows, numbers as floats (``timesteps`` as int).
    """
    with open(path, newline="", encoding="utf-8") as f:
        rows = [{k: float(v) for k, v in row.items() if v not in (None, "")} for row in csv.DictReader(f)]
    for row in rows:
        row["timesteps"] = int(row["timesteps"])
    return rows


class EvalCurveCallback(BaseCallback):
    """Evaluate the greedy policy every ``eval_freq`` env steps, at the start and at the end of training.

    Rows go to ``csv_path`` and to the SB3 logger (``eval/mean_return``, ``eval/std_return``,
    ``eval/query_rate``, ``time/wall_time``), so they reach TensorBoard when the model has a
    ``tensorboard_log``. Evaluation never asks the expert (``model.predict`` is used) and never
    stores transitions. When training resumes from a checkpoint (``learn(reset_num_timesteps=False)``),
    rows past the restart step are dropped from ``csv_path`` and the schedule goes on from the
    last row left; pass the checkpoint's times as ``wall_time_offset`` / ``train_time_offset``.

    :param eval_env: the evaluation VecEnv (one env of the PettingZoo env itself, usually).
    :param eval_freq: env steps between evaluations (0: only at the start and the end).
    :param n_eval_episodes: episodes per evaluation.
    :param csv_path: the CSV file (``None``: logger only).
    :param eval_seed: re-seed ``eval_env`` with it before each evaluation, so each one meets the same
        initial states (``None``: let the env's episodes run on).
    :param expert_callback: an :class:`~sb3_qmix.expert.ExpertExplorationCallback` whose query
        rate so far goes into each row.
    :param deterministic: greedy actions.
    :param wall_time_offset: seconds already spent before this ``learn`` call (a resumed run).
    :param train_time_offset: training seconds already spent before this ``learn`` call.
    :param verbose: 1 prints each evaluation on one line.
    :param print_table: also print the logger's table at each evaluation (where the logger writes to
        stdout); ``False`` keeps evaluations to their one line and the table to the other outputs.
    """

    def __init__(
        self,
        eval_env: VecEnv,
        eval_freq: int,
        n_eval_episodes: int = 20,
        csv_path: str | os.PathLike[str] | None = None,
        eval_seed: int | None = None,
        expert_callback: Any = None,
        deterministic: bool = True,
        wall_time_offset: float = 0.0,
        train_time_offset: float = 0.0,
        verbose: int = 0,
        print_table: bool = True,
    ) -> None:
        super().__init__(verbose)
        self.print_table = print_table
        if eval_freq < 0 or n_eval_episodes < 1:
            raise ValueError(f"need eval_freq >= 0 and n_eval_episodes >= 1, got {eval_freq}, {n_eval_episodes}.")
        self.eval_env = eval_env
        self.eval_freq = int(eval_freq)
        self.n_eval_episodes = int(n_eval_episodes)
        self.csv_path = csv_path
        self.eval_seed = eval_seed
        self.expert_callback = expert_callback
        self.deterministic = deterministic
        self.wall_time_offset = float(wall_time_offset)
        self.train_time_offset = float(train_time_offset)
        self.rows: list[dict[str, float]] = []
        self._start = time.perf_counter()
        self._eval_seconds = 0.0
        self._next = 0

    # ------------------------------------------------------------------ time
    @property
    def wall_time(self) -> float:
        """Seconds since the run started (over every restart), evaluations included."""
        return self.wall_time_offset + time.perf_counter() - self._start

    @property
    def train_time(self) -> float:
        """:attr:`wall_time` without the time spent in evaluations."""
        return self.train_time_offset + time.perf_counter() - self._start - self._eval_seconds

    # ------------------------------------------------------------------ SB3 events
    def _on_training_start(self) -> None:
        self._start = time.perf_counter()
        self._eval_seconds = 0.0
        now = self.num_timesteps
        if self.csv_path is not None and os.path.isfile(self.csv_path):
            kept = [row for row in read_curve(self.csv_path) if row["timesteps"] <= now]  # drop rows past a restart
            self.rows = kept
            self._rewrite()
        if self.rows:
            last = int(self.rows[-1]["timesteps"])
            self._next = self._after(last)
            if last < now and now >= self._next:
                self._evaluate()
        else:
            self._evaluate()

    def _on_step(self) -> bool:
        if self.eval_freq > 0 and self.num_timesteps >= self._next:
            self._evaluate()
        return True

    def _on_training_end(self) -> None:
        if not self.rows or self.rows[-1]["timesteps"] < self.num_timesteps:
            self._evaluate()

    # ------------------------------------------------------------------ internals
    def _after(self, step: int) -> int:
        """First evaluation step of the schedule after ``step``."""
        if self.eval_freq == 0:
            return np.iinfo(np.int64).max
        return (step // self.eval_freq + 1) * self.eval_freq

    def _evaluate(self) -> None:
        start = time.perf_counter()
        if self.eval_seed is not None:
            self.eval_env.seed(self.eval_seed)
        mean, std = mean_return(self.model, self.eval_env, self.n_eval_episodes, self.deterministic)
        self._eval_seconds += time.perf_counter() - start
        expert = self.expert_callback
        row = {
            "timesteps": int(self.num_timesteps),
            "mean_return": float(mean),
            "std_return": float(std),
            "query_rate": float(expert.query_rate) if expert is not None else 0.0,
            "n_queries": float(expert.n_queries) if expert is not None else 0.0,
            "wall_time": self.wall_time,
            "train_time": self.train_time,
        }
        self.rows.append(row)
        self._next = self._after(int(self.num_timesteps))
        if self.csv_path is not None:
            new = not os.path.isfile(self.csv_path)
            with open(self.csv_path, "a", newline="", encoding="utf-8") as f:
                writer = csv.DictWriter(f, fieldnames=CSV_COLUMNS)
                if new:
                    writer.writeheader()
                writer.writerow(_format(row))
        self.logger.record("eval/mean_return", row["mean_return"])
        self.logger.record("eval/std_return", row["std_return"])
        self.logger.record("eval/query_rate", row["query_rate"])
        self.logger.record("time/wall_time", row["wall_time"])
        self._dump()
        if self.verbose >= 1:
            print(
                f"eval at {row['timesteps']} steps: return {mean:.2f} +/- {std:.2f}, "
                f"query rate {row['query_rate']:.3f}, {row['wall_time']:.0f} s",
                flush=True,
            )

    def _dump(self) -> None:
        """Write the logger's values at this step (TensorBoard, CSV, and stdout when ``print_table``)."""
        formats = self.logger.output_formats
        if not self.print_table:
            self.logger.output_formats = [f for f in formats if not isinstance(f, HumanOutputFormat)]
        try:
            self.logger.dump(self.num_timesteps)
        finally:
            self.logger.output_formats = formats

    def _rewrite(self) -> None:
        assert self.csv_path is not None
        tmp = f"{self.csv_path}.tmp"
        with open(tmp, "w", newline="", encoding="utf-8") as f:
            writer = csv.DictWriter(f, fieldnames=CSV_COLUMNS)
            writer.writeheader()
            writer.writerows(_format(row) for row in self.rows)
        os.replace(tmp, self.csv_path)


def _format(row: dict[str, float]) -> dict[str, str]:
    return {k: (str(int(v)) if k in ("timesteps", "n_queries") else f"{v:.6g}") for k, v in row.items() if k in CSV_COLUMNS}


def scripted_reference(env: str) -> tuple[str, Any] | None:
    """The scripted policy a run on ``env`` is compared with, where one fits.

    :param env: env name.
    :return: ``(its name, the planner)``: the Hungarian policy with a velocity lead on simple_spread,
        the grid experts on RWARE and LBF; ``None`` elsewhere.
    """
    from sb3_qmix.envs.mpe2_versions import is_simple_spread
    from sb3_qmix.planners import HungarianPlanner, LbfPlanner, RwarePlanner

    if is_simple_spread(env):
        return "Hungarian scripted (velocity lead)", HungarianPlanner(velocity_lead=True)
    family = env.rpartition(":")[0].split(".")[0]
    if family == "rware":
        return "RwarePlanner (the grid expert)", RwarePlanner()
    if family == "lbforaging":
        return "LbfPlanner (the grid expert)", LbfPlanner()
    return None


def reference_returns(env: str, env_kwargs: dict[str, Any] | None, n_eval_episodes: int, seed: int) -> dict[str, float | None]:
    """Team returns of a uniformly random and the scripted policy (:func:`scripted_reference`, where one fits).

    Measured like the evaluation curve: one PettingZoo env seeded with ``seed``, ``n_eval_episodes``
    episodes. They anchor "steps to 90% of the random-to-scripted gap" in the results table.

    :param env: env name.
    :param env_kwargs: env keyword arguments.
    :param n_eval_episodes: episodes per policy.
    :param seed: evaluation seed.
    :return: ``{"random": R, "scripted": S}`` (``scripted`` is ``None`` where no scripted policy fits).
    """
    from sb3_qmix.envs.make import make_ma_vec_env
    from sb3_qmix.planners import RandomPlanner

    def score(policy: Any) -> float:
        vec = make_ma_vec_env(env, n_envs=1, seed=seed, env_kwargs=env_kwargs or None, vectorized=False)
        try:
            mean, _ = mean_return(policy, vec, n_eval_episodes)
        finally:
            vec.close()
        return float(mean)

    out: dict[str, float | None] = {"random": score(RandomPlanner(0)), "scripted": None}
    scripted = scripted_reference(env)
    if scripted is not None:
        out["scripted"] = score(scripted[1])
    return out
