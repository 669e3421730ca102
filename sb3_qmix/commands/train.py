"""``sb3-qmix train``: train QMIX, report the final evaluation beside baselines, save the model."""

from __future__ import annotations

import argparse
import os
import time

POLICIES = ("AttnPolicy", "MlpPolicy", "RnnPolicy")  # QMIX.policy_aliases, without importing torch for --help


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``train``.

    :param subparsers: the CLI's subparsers.
    :return: the parser.
    """
    parser = subparsers.add_parser(
        "train",
        help="train QMIX (default: AttnPolicy on simple_spread N=3) and save it",
        description="Train QMIX, print progress and the final evaluation (team return over --eval-episodes "
        "episodes of the real mpe2 env, beside a random and a scripted Hungarian policy), save the model.",
    )
    parser.add_argument("--env", default="simple_spread_v3", help="mpe2 name, built-in name or package.module:factory")
    parser.add_argument("--n-agents", type=int, default=3, help="N for simple_spread")
    parser.add_argument("--policy", default="AttnPolicy", choices=POLICIES)
    parser.add_argument("--total-timesteps", type=int, default=200_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--log-dir", default="runs/qmix", help="where model.zip and TensorBoard logs go")
    parser.add_argument("--eval-episodes", type=int, default=100)
    parser.add_argument("--threads", type=int, default=1, help="torch threads (1 is fastest for these small nets)")
    parser.add_argument("--progress", action="store_true", help="show a progress bar")
    parser.set_defaults(func=run)
    return parser


def run(args: argparse.Namespace) -> int:
    """Run the training job.

    :param args: parsed arguments.
    :return: exit code.
    """
    import torch as th
    from stable_baselines3.common.evaluation import evaluate_policy

    from sb3_qmix.envs import make_ma_vec_env
    from sb3_qmix.planners import RandomPlanner
    from sb3_qmix.qmix import QMIX

    th.set_num_threads(args.threads)
    env_kwargs = dict(N=args.n_agents) if args.env == "simple_spread_v3" else None
    os.makedirs(args.log_dir, exist_ok=True)
    try:  # TensorBoard logs only where it is installed (the `dev` extra brings it)
        import tensorboard  # noqa: F401

        tensorboard_log: str | None = args.log_dir
    except ImportError:
        tensorboard_log = None
    model = QMIX(args.policy, args.env, env_kwargs=env_kwargs, seed=args.seed, verbose=1, tensorboard_log=tensorboard_log)
    print(f"Training QMIX {args.policy} on {args.env} for {args.total_timesteps} steps ({model.n_envs} envs)")
    start = time.perf_counter()
    model.learn(args.total_timesteps, progress_bar=args.progress, log_interval=100)
    seconds = time.perf_counter() - start
    path = os.path.join(args.log_dir, "model.zip")
    model.save(path)

    # Evaluate on the env itself (PettingZoo, not the vectorized port), the same seeds for every policy.
    def score(policy) -> tuple[float, float]:  # noqa: ANN001
        eval_env = make_ma_vec_env(args.env, n_envs=1, seed=10_000, env_kwargs=env_kwargs)
        return evaluate_policy(policy, eval_env, n_eval_episodes=args.eval_episodes, deterministic=True)

    rows = [("QMIX", *score(model)), ("uniform random", *score(RandomPlanner(args.seed)))]
    if args.env == "simple_spread_v3":
        from sb3_qmix.planners import HungarianPlanner

        rows.append(("Hungarian scripted (velocity lead)", *score(HungarianPlanner(velocity_lead=True))))
    print(f"\nTrained {args.total_timesteps} steps in {seconds:.0f} s ({args.total_timesteps / seconds:.0f} steps/s)")
    print(f"Final evaluation, team return over {args.eval_episodes} episodes:")
    for name, mean, std in rows:
        print(f"  {name:<36} {mean:8.1f} ± {std:.1f}")
    print(f"Model saved to {path}")
    return 0
