"""Training speed of QMIX on VecSimpleSpread: env steps/s and wall time to a target team return.

    python benchmarks/train_speed.py --seed 0                          # the fast preset, 5M steps
    python benchmarks/train_speed.py --seed 0 --set learning_rate=1e-3 target_update_interval=2000 \
        exploration_final_eps=0.05                                     # the previous preset
    python benchmarks/train_speed.py --eval-freq 100000 --stop-at-target --stop-timesteps 2000000 \
        --set gamma=0.85                                               # screen a lever on the 5M schedules
    python benchmarks/train_speed.py --seed 0 --late-updates 2500000 16 32   # 16 updates per round from 2.5M on
    py-spy record -f raw -o prof.txt -- python benchmarks/train_speed.py --total-timesteps 500000  # profile

The clock starts when the process does (a cold start: imports and model construction included)
and excludes only the periodic evaluations, which run on a separate ``VecSimpleSpread`` (same
dynamics as mpe2, verified step by step in the tests) with greedy actions. Prints one line per
evaluation and a summary: throughput, the update-to-data ratio
(gradient updates of ``batch_size`` episodes per collected episode), and the training wall
time at which the evaluation return first reached ``--target``; the final model is also
evaluated on mpe2's own simple_spread (100 episodes).
"""

from __future__ import annotations

import time

PROCESS_START = time.perf_counter()  # before the heavy imports: the clock of a cold start

import argparse  # noqa: E402
import json  # noqa: E402

import torch as th  # noqa: E402
from common import parse_overrides  # noqa: E402
from stable_baselines3.common.callbacks import BaseCallback  # noqa: E402
from stable_baselines3.common.evaluation import evaluate_policy  # noqa: E402
from stable_baselines3.common.utils import LinearSchedule  # noqa: E402
from stable_baselines3.common.vec_env import VecMonitor  # noqa: E402

from sb3_qmix import QMIX  # noqa: E402
from sb3_qmix.envs import VecSimpleSpread, make_ma_vec_env  # noqa: E402

#: the preset this benchmark measures (examples/fast_preset.py): 64 worlds, one update of 32 episodes
#: per 8 collected episodes, a learning rate decayed linearly from 2e-3 to 2e-5, a hard target
#: update every 16,000 env steps (80 updates) and a final epsilon of 0.02 (docs/results.md)
FAST_PRESET = dict(
    n_envs=64,
    train_freq=(25, "step"),
    gradient_steps=8,
    learning_starts=10_000,
    learning_rate=LinearSchedule(2e-3, 2e-5, end_fraction=1.0),
    target_update_interval=16_000,
    exploration_final_eps=0.02,
)
#: the preset before (docs/results.md, "Training fast on VecSimpleSpread"): ``--set`` these to rerun it
PREVIOUS_PRESET = dict(learning_rate=1e-3, target_update_interval=2_000, exploration_final_eps=0.05)


class TimedEvaluation(BaseCallback):
    """Evaluate every ``eval_freq`` env steps; keep a clock of training time that excludes evaluation."""

    def __init__(
        self,
        eval_env: VecMonitor,
        eval_freq: int,
        episodes: int,
        target: float,
        start: float,
        stop_at_target: bool = False,
        stop_timesteps: int | None = None,
    ) -> None:
        super().__init__()
        self.eval_env, self.eval_freq, self.episodes, self.target = eval_env, eval_freq, episodes, target
        self.stop_at_target, self.stop_timesteps = stop_at_target, stop_timesteps
        self.start, self.eval_seconds, self.next_eval = start, 0.0, eval_freq
        self.rows: list[dict[str, float]] = []
        self.time_to_target: float | None = None

    def train_seconds(self) -> float:
        return time.perf_counter() - self.start - self.eval_seconds

    def _on_step(self) -> bool:
        if self.num_timesteps >= self.next_eval:
            self.next_eval += self.eval_freq
            self.evaluate()
        if self.stop_timesteps is not None and self.num_timesteps >= self.stop_timesteps:
            return False
        return not (self.stop_at_target and self.time_to_target is not None)

    def evaluate(self) -> None:
        began, seconds = time.perf_counter(), self.train_seconds()
        mean, std = evaluate_policy(self.model, self.eval_env, n_eval_episodes=self.episodes, deterministic=True)
        self.eval_seconds += time.perf_counter() - began
        row = dict(
            timesteps=self.num_timesteps, train_seconds=round(seconds, 1), mean=round(float(mean), 2), std=round(float(std), 2)
        )
        self.rows.append(row)
        if self.time_to_target is None and mean >= self.target:
            self.time_to_target = seconds
        print(json.dumps(row), flush=True)


class UpdatePhases(BaseCallback):
    """Change the update schedule during the run: from each phase's first env step on, its updates per round.

    :param phases: ``(from_step, gradient_steps, batch_size)`` rows; ``None`` keeps the model's own setting.
    """

    def __init__(self, phases: list[tuple[int, int | None, int | None]]) -> None:
        super().__init__()
        self.phases = sorted(phases)

    def _on_training_start(self) -> None:
        self.own = (self.model.gradient_steps, self.model.batch_size)
        self._on_step()

    def _on_step(self) -> bool:
        started = [phase for phase in self.phases if phase[0] <= self.num_timesteps]
        if started:
            _, gradient_steps, batch_size = started[-1]
            self.model.gradient_steps = self.own[0] if gradient_steps is None else gradient_steps
            self.model.batch_size = self.own[1] if batch_size is None else batch_size
        return True


def _parse_args() -> argparse.Namespace:
    """:return: the command line."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy", default="MlpPolicy")
    parser.add_argument("--total-timesteps", type=int, default=5_000_000)
    parser.add_argument("--n-agents", type=int, default=3)
    parser.add_argument("--target", type=float, default=-34.0, help="team return whose first reach is timed")
    parser.add_argument("--eval-freq", type=int, default=250_000)
    parser.add_argument(
        "--stop-at-target", action="store_true", help="end training at the first evaluation that reaches --target"
    )
    parser.add_argument("--eval-episodes", type=int, default=200)
    parser.add_argument(
        "--stop-timesteps",
        type=int,
        default=None,
        help="end training after this many env steps; the schedules still span --total-timesteps",
    )
    parser.add_argument(
        "--lr-final",
        type=float,
        default=None,
        help="decay the learning rate linearly from its start to this value over --total-timesteps",
    )
    parser.add_argument(
        "--early-gradient-steps",
        type=int,
        nargs=2,
        metavar=("K", "STEPS"),
        help="K gradient steps per round for the first STEPS env steps, then the preset's",
    )
    parser.add_argument(
        "--late-updates",
        type=int,
        nargs=3,
        metavar=("STEPS", "K", "BATCH"),
        help="from env step STEPS on, K gradient steps of BATCH episodes per round",
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument(
        "--set",
        nargs="*",
        default=[],
        metavar="KEY=VALUE",
        help="QMIX keyword overrides of the preset (the previous preset: "
        + " ".join(f"{k}={v}" for k, v in PREVIOUS_PRESET.items())
        + ")",
    )
    return parser.parse_args()


def _qmix_kwargs(args: argparse.Namespace) -> dict:
    """The fast preset with the ``--set`` overrides, its learning rate decayed to ``--lr-final`` if given."""
    kwargs = {**FAST_PRESET, **parse_overrides(args.set)}
    if args.lr_final is not None:
        start_lr = kwargs["learning_rate"]
        start_lr = start_lr.start if isinstance(start_lr, LinearSchedule) else start_lr
        kwargs["learning_rate"] = LinearSchedule(start_lr, args.lr_final, end_fraction=1.0)
    return kwargs


def _update_phases(args: argparse.Namespace) -> list[tuple[int, int | None, int | None]]:
    """The :class:`UpdatePhases` rows of ``--early-gradient-steps`` and ``--late-updates``."""
    phases: list[tuple[int, int | None, int | None]] = []
    if args.early_gradient_steps:  # K updates until STEPS, then the preset's
        k, until = args.early_gradient_steps
        phases += [(0, k, None), (until, None, None)]
    if args.late_updates:
        phases.append(tuple(args.late_updates))
    return phases


def _summary(args: argparse.Namespace, kwargs: dict, model: QMIX, timer: TimedEvaluation, train_seconds: float) -> dict:
    """:return: the printed summary: throughput, updates, returns and the time to ``--target``."""
    # The final model once more on mpe2 itself (PettingZoo, not the port), as benchmarks/spread.py evaluates.
    mpe2_env = make_ma_vec_env("simple_spread_v3", n_envs=1, seed=10_000, env_kwargs=dict(N=args.n_agents))
    mpe2_mean, mpe2_std = evaluate_policy(model, mpe2_env, n_eval_episodes=100, deterministic=True)

    episodes = model.num_timesteps / model.max_episode_length
    return dict(
        policy=args.policy,
        settings=kwargs,
        threads=args.threads,
        total_timesteps=model.num_timesteps,
        train_seconds=round(train_seconds, 1),
        steps_per_second=round(model.num_timesteps / train_seconds),
        updates=model._n_updates,
        updates_per_episode=round(model._n_updates / episodes, 3),
        final_return=timer.rows[-1]["mean"],
        best_return=max(row["mean"] for row in timer.rows),
        final_return_mpe2=f"{mpe2_mean:.1f} ± {mpe2_std:.1f} (100 episodes)",
        target=args.target,
        seconds_to_target=None if timer.time_to_target is None else round(timer.time_to_target, 1),
    )


def main() -> None:
    args = _parse_args()
    th.set_num_threads(args.threads)

    kwargs = _qmix_kwargs(args)
    start = PROCESS_START
    model = QMIX(args.policy, "simple_spread_v3", env_kwargs=dict(N=args.n_agents), seed=args.seed, **kwargs)
    eval_env = VecMonitor(VecSimpleSpread(n_envs=args.eval_episodes, N=args.n_agents, seed=10_000))
    timer = TimedEvaluation(
        eval_env, args.eval_freq, args.eval_episodes, args.target, start, args.stop_at_target, args.stop_timesteps
    )
    model.learn(args.total_timesteps, callback=[timer, UpdatePhases(_update_phases(args))])
    train_seconds = timer.train_seconds()
    if not timer.rows or timer.rows[-1]["timesteps"] < model.num_timesteps:
        timer.evaluate()
    print(json.dumps(_summary(args, kwargs, model, timer, train_seconds), default=repr))


if __name__ == "__main__":
    main()
