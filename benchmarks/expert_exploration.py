"""Does expert exploration help? QMIX against QMIX + an A* expert on simple_spread.

    python benchmarks/expert_exploration.py                       # 60k steps, seeds 0 1 2, 2 workers
    python benchmarks/expert_exploration.py --steps 30000 --seeds 0 1 2 --eval-interval 5000 --workers 2

For each seed it trains ``QMIX(policy, "simple_spread_v3", seed=seed, ensemble_size=K)`` (the
default VecSimpleSpread x 8, N=3, QMIX defaults unless ``--set``) in each arm of ``--arms``:

- ``qmix``: no callback;
- ``expert``: an :class:`~sb3_qmix.ExpertExplorationCallback` around
  :class:`~sb3_qmix.planners.AStarPlanner` (adaptive threshold, ``--target-query-rate``);
- ``margin``: the same with the DQfD margin loss (``--expert-margin``, 1.0 unless given).

Both arms build the same ensemble, so the callback is the only difference. Every
``--eval-interval`` env steps (and at step 0) the greedy policy is evaluated on
``--eval-episodes`` episodes of the real mpe2 env (``make_ma_vec_env(..., n_envs=1, seed=10_000)``,
the same initial states each time), and at the end on ``--episodes`` episodes. A uniform-random
policy and :class:`~sb3_qmix.planners.HungarianPlanner` (velocity lead) are evaluated on the
same episodes as references; "steps to X% of the gap" is the first evaluation step whose return
reaches ``random + X * (scripted - random)`` (both on the curve's episodes).

Outputs: a CSV of the curves (``--csv``), a PNG of mean and 95% t-interval over seeds
(``--png``), and a markdown table on stdout. Runs go to ``--workers`` processes.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import csv
import multiprocessing
import time

import numpy as np
import torch as th
from common import parse_overrides
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_qmix import QMIX, ExpertExplorationCallback
from sb3_qmix.envs import make_ma_vec_env
from sb3_qmix.planners import AStarPlanner, HungarianPlanner, RandomPlanner

ARM_NAMES = {"qmix": "QMIX", "expert": "QMIX + A*", "margin": "QMIX + A* + margin"}


def evaluate(policy, n_agents: int, episodes: int) -> float:
    # A fresh real mpe2 env seeded once: every policy and every call meets the same initial states.
    env = make_ma_vec_env("simple_spread_v3", n_envs=1, seed=10_000, env_kwargs=dict(N=n_agents))
    mean, _ = evaluate_policy(policy, env, n_eval_episodes=episodes, deterministic=True)
    env.close()
    return float(mean)


class PeriodicEval(BaseCallback):
    """Greedy evaluation every ``interval`` env steps; its time is kept out of the training time."""

    def __init__(self, interval: int, n_agents: int, episodes: int) -> None:
        super().__init__()
        self.interval, self.n_agents, self.episodes = interval, n_agents, episodes
        self.curve: list[tuple[int, float]] = []
        self.eval_seconds = 0.0
        self._next = 0

    def _eval(self) -> None:
        start = time.perf_counter()
        self.curve.append((self.num_timesteps, evaluate(self.model, self.n_agents, self.episodes)))
        self.eval_seconds += time.perf_counter() - start
        self._next = self.num_timesteps + self.interval

    def _on_training_start(self) -> None:
        self._eval()

    def _on_step(self) -> bool:
        if self.num_timesteps >= self._next:
            self._eval()
        return True


def run_one(args: argparse.Namespace, seed: int, arm: str, overrides: dict) -> dict:
    th.set_num_threads(args.threads)
    kwargs = dict(overrides)
    if args.n_agents != 3:
        kwargs["env_kwargs"] = dict(N=args.n_agents)
    model = QMIX(args.policy, "simple_spread_v3", seed=seed, ensemble_size=args.ensemble_size, **kwargs)
    evaluator = PeriodicEval(args.eval_interval, args.n_agents, args.eval_episodes)
    expert = None
    callbacks: list[BaseCallback] = [evaluator]
    if arm != "qmix":
        expert = ExpertExplorationCallback(
            AStarPlanner(),
            uncertainty_threshold="adaptive",
            target_query_rate=args.target_query_rate,
            max_query_fraction=args.max_query_fraction,
            plan_horizon=args.plan_horizon,
            margin_loss_weight=(args.expert_margin or 1.0) if arm == "margin" else None,
        )
        callbacks.insert(0, expert)
    start = time.perf_counter()
    model.learn(args.steps, callback=CallbackList(callbacks))
    seconds = time.perf_counter() - start - evaluator.eval_seconds
    if not evaluator.curve or evaluator.curve[-1][0] < model.num_timesteps:
        evaluator.curve.append((model.num_timesteps, evaluate(model, args.n_agents, args.eval_episodes)))
    final = evaluate(model, args.n_agents, args.episodes)
    result = dict(
        seed=seed,
        arm=arm,
        curve=evaluator.curve,
        final=final,
        train_seconds=seconds,
        query_rate=expert.query_rate if expert else None,
        plans=expert.n_plans if expert else None,
        failures=expert.n_failures if expert else None,
    )
    print(f"seed {seed} {ARM_NAMES[arm]}: final return {final:.1f} ({seconds:.0f} s train)", flush=True)
    return result


def ci95(values: np.ndarray) -> tuple[float, float]:
    """Mean and half-width of the 95% t-interval (over axis 0)."""
    from scipy import stats

    values = np.asarray(values, dtype=np.float64)
    n = values.shape[0]
    mean = values.mean(0)
    if n < 2:
        return mean, np.zeros_like(mean)
    return mean, stats.t.ppf(0.975, n - 1) * values.std(0, ddof=1) / np.sqrt(n)


def steps_to(curve: list[tuple[int, float]], target: float) -> int | None:
    return next((step for step, ret in curve if ret >= target), None)


def fmt_ci(values, digits: int = 1) -> str:
    mean, half = ci95(np.asarray(values, dtype=np.float64))
    return f"{float(mean):.{digits}f} ± {float(half):.{digits}f}"


def _parse_args() -> argparse.Namespace:
    """:return: the command line."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=60_000, help="env steps of training per run")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--arms", nargs="+", default=["qmix", "expert"], choices=list(ARM_NAMES))
    parser.add_argument("--policy", default="AttnPolicy")
    parser.add_argument("--n-agents", type=int, default=3)
    parser.add_argument("--eval-interval", type=int, default=10_000, help="env steps between evaluations")
    parser.add_argument("--eval-episodes", type=int, default=20, help="episodes per periodic evaluation")
    parser.add_argument("--episodes", type=int, default=100, help="episodes of the final evaluation")
    parser.add_argument("--ensemble-size", type=int, default=5)
    parser.add_argument("--target-query-rate", type=float, default=0.1)
    parser.add_argument("--max-query-fraction", type=float, default=0.25)
    parser.add_argument("--plan-horizon", type=int, default=1)
    parser.add_argument("--expert-margin", type=float, default=0.0, help="margin-loss weight of the 'margin' arm (0: 1.0)")
    parser.add_argument("--gap", type=float, nargs="+", default=[0.5, 0.9], help="fractions of the random-to-scripted gap")
    parser.add_argument("--workers", type=int, default=2, help="training processes in parallel")
    parser.add_argument("--threads", type=int, default=1, help="torch threads per process")
    parser.add_argument("--csv", default="docs/expert_curves.csv")
    parser.add_argument("--png", default="docs/expert_curves.png")
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="QMIX keyword overrides")
    return parser.parse_args()


def _train_runs(args: argparse.Namespace, overrides: dict) -> tuple[list[dict], dict[str, tuple[float, float]], float]:
    """Train every seed of every arm in ``--workers`` processes; evaluate the references meanwhile.

    :return: the runs' results, each reference's (curve-episodes, final-episodes) return, and the wall time
    """
    wall = time.perf_counter()
    jobs = [(seed, arm) for seed in args.seeds for arm in args.arms]
    with concurrent.futures.ProcessPoolExecutor(args.workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = [pool.submit(run_one, args, seed, arm, overrides) for seed, arm in jobs]
        # Baselines in the parent while the workers train: same episodes as the curves and the final eval.
        refs = {}
        for name, make in (("uniform random", lambda: RandomPlanner(0)), ("Hungarian scripted", HungarianPlanner)):
            refs[name] = (evaluate(make(), args.n_agents, args.eval_episodes), evaluate(make(), args.n_agents, args.episodes))
        results = [f.result() for f in futures]
    wall = time.perf_counter() - wall
    return results, refs, wall


def _write_curves(path: str, results: list[dict]) -> None:
    """The curves as CSV rows: arm, seed, env steps, evaluation return."""
    with open(path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["arm", "seed", "env_steps", "eval_return"])
        for r in results:
            for step, ret in r["curve"]:
                writer.writerow([r["arm"], r["seed"], step, f"{ret:.3f}"])


def _plot_curves(
    args: argparse.Namespace, results: list[dict], rand_curve: float, scripted_curve: float, targets: dict[float, float]
) -> None:
    """Mean and 95% t-interval over seeds of each arm's curve, with the references, into ``--png``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.2))
    for arm in args.arms:
        runs = [r for r in results if r["arm"] == arm]
        n = min(len(r["curve"]) for r in runs)
        steps = np.array([s for s, _ in runs[0]["curve"][:n]])
        mean, half = ci95(np.array([[ret for _, ret in r["curve"][:n]] for r in runs]))
        ax.plot(steps, mean, label=f"{ARM_NAMES[arm]} ({len(runs)} seeds)")
        ax.fill_between(steps, mean - half, mean + half, alpha=0.25)
    ax.axhline(scripted_curve, color="k", ls="--", lw=1, label=f"Hungarian scripted ({scripted_curve:.1f})")
    ax.axhline(rand_curve, color="gray", ls=":", lw=1, label=f"uniform random ({rand_curve:.1f})")
    ax.axhline(targets[max(args.gap)], color="g", ls="-.", lw=0.8, label=f"{max(args.gap):.0%} of the gap")
    ax.set_xlabel("env steps")
    ax.set_ylabel(f"team return ({args.eval_episodes} greedy episodes)")
    ax.set_title(f"simple_spread N={args.n_agents}, {args.policy}, K={args.ensemble_size}: mean and 95% CI over seeds")
    ax.legend(fontsize=8, loc="lower right")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(args.png, dpi=120)


def _print_report(
    args: argparse.Namespace, results: list[dict], refs: dict, targets: dict[float, float], overrides: dict, wall: float
) -> None:
    """The settings line and the markdown table: per run, per arm (mean and 95% CI) and the references."""
    print(
        f"\nsimple_spread N={args.n_agents}, VecSimpleSpread x8, {args.policy}, K={args.ensemble_size}, "
        f"{args.steps} env steps per run, seeds {args.seeds}, target_query_rate={args.target_query_rate}, "
        f"plan_horizon={args.plan_horizon}, overrides={overrides}; curves: {args.eval_episodes} greedy episodes "
        f"every {args.eval_interval} steps; final: {args.episodes} episodes; wall {wall:.0f} s with {args.workers} workers"
    )
    gap_cols = " | ".join(f"steps to {g:.0%} of gap ({targets[g]:.1f})" for g in args.gap)
    print(f"\n| method | seed | final return ({args.episodes} ep) | {gap_cols} | query rate | plans | failures | train s |")
    print("|---|---|---|" + "---|" * len(args.gap) + "---|---|---|---|")
    for arm in args.arms:
        runs = sorted((r for r in results if r["arm"] == arm), key=lambda r: r["seed"])
        for r in runs:
            reached = " | ".join(str(steps_to(r["curve"], targets[g]) or f"not by {r['curve'][-1][0]}") for g in args.gap)
            extra = f"{r['query_rate']:.3f} | {r['plans']} | {r['failures']}" if r["query_rate"] is not None else "- | - | -"
            print(f"| {ARM_NAMES[arm]} | {r['seed']} | {r['final']:.1f} | {reached} | {extra} | {r['train_seconds']:.0f} |")
        finals = [r["final"] for r in runs]
        n_reached = [sum(steps_to(r["curve"], targets[g]) is not None for r in runs) for g in args.gap]
        reached = " | ".join(f"{n}/{len(runs)} seeds" for n in n_reached)
        qr = fmt_ci([r["query_rate"] for r in runs], 3) if runs[0]["query_rate"] is not None else "-"
        secs = np.mean([r["train_seconds"] for r in runs])
        print(f"| **{ARM_NAMES[arm]}, mean ± 95% CI** | all | **{fmt_ci(finals)}** | {reached} | {qr} | | | {secs:.0f} |")
    for name, (_, final) in refs.items():
        print(f"| {name} | - | {final:.1f} |" + " |" * (len(args.gap) + 4))
    print(f"\nwrote {args.csv} and {args.png}")


def main() -> None:
    args = _parse_args()
    th.set_num_threads(args.threads)
    overrides = parse_overrides(args.set)
    results, refs, wall = _train_runs(args, overrides)
    rand_curve, scripted_curve = refs["uniform random"][0], refs["Hungarian scripted"][0]
    targets = {g: rand_curve + g * (scripted_curve - rand_curve) for g in args.gap}
    _write_curves(args.csv, results)
    _plot_curves(args, results, rand_curve, scripted_curve, targets)
    _print_report(args, results, refs, targets, overrides, wall)


if __name__ == "__main__":
    main()
