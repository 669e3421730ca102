"""``sb3-qmix eval``: evaluate a saved model on the PettingZoo env, optionally with an expert, and render a GIF."""

from __future__ import annotations

import argparse
import os
import sys
from typing import Any

EXPERTS = ("astar", "hungarian", "random", "llm")


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``eval``.

    :param subparsers: the CLI's subparsers.
    :return: the parser.
    """
    parser = subparsers.add_parser(
        "eval",
        help="evaluate a saved model (mean ± std team return); --render writes a GIF of an episode",
        description="Evaluate MODEL.zip with greedy actions on the real PettingZoo env. With --expert and "
        "--threshold, the expert also chooses the joint action wherever the model's ensemble uncertainty "
        "(model.predict_uncertainty, env reward units) exceeds the threshold, and that is evaluated too. --render "
        "writes one episode (mpe2's rgb_array frames) as a GIF, the expert's steps marked with a red border.",
    )
    parser.add_argument("model", metavar="MODEL.zip", help="a model saved by `sb3-qmix train` / `benchmark`")
    parser.add_argument("--env", default="simple_spread_v3", help="mpe2 name, built-in name or package.module:factory")
    parser.add_argument("--n-agents", type=int, default=None, help="N for simple_spread (default: the model's)")
    parser.add_argument("--episodes", type=int, default=10, help="evaluation episodes")
    parser.add_argument("--seed", type=int, default=10_000, help="seed of the evaluation env")
    parser.add_argument("--render", default=None, metavar="OUT.gif", help="write one episode as a GIF")
    parser.add_argument("--fps", type=float, default=5.0, help="GIF frames per second")
    parser.add_argument("--expert", choices=EXPERTS, default=None, help="expert planner standing by")
    parser.add_argument("--threshold", type=float, default=None, help="uncertainty above which the expert acts")
    parser.add_argument("--expert-mode", choices=("actions", "allocate"), default=None,
                        help="llm expert: pick moves (actions) or allocate landmarks that A* reaches (allocate); "
                        "default: the adapter's mode, else actions")  # fmt: skip
    parser.add_argument("--adapter", default=None, help="llm expert: a LoRA adapter folder from `sb3-qmix finetune`")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.set_defaults(func=run)
    return parser


def run(args: argparse.Namespace) -> int:
    """Evaluate.

    :param args: parsed arguments.
    :return: exit code (2: bad input).
    """

    def fail(message: str) -> int:
        print(f"sb3-qmix eval: error: {message}", file=sys.stderr)
        return 2

    if not os.path.isfile(args.model):
        return fail(f"{args.model}: no such file. Fix: give a model.zip saved by `sb3-qmix train` or `benchmark`.")
    if args.expert is not None and args.threshold is None:
        return fail("--expert needs --threshold (the uncertainty above which the expert acts; eval prints the model's).")
    if args.episodes < 1 or args.fps <= 0:
        return fail("--episodes must be >= 1 and --fps > 0.")

    import numpy as np
    import torch as th

    from sb3_qmix.envs import make_ma_vec_env
    from sb3_qmix.experiments.build import make_planner
    from sb3_qmix.experiments.config import ExpertSettings
    from sb3_qmix.experiments.evaluation import mean_return
    from sb3_qmix.experiments.rendering import UncertaintyGatedPolicy, record_episode_gif
    from sb3_qmix.qmix import QMIX

    th.set_num_threads(args.threads)
    try:
        model = QMIX.load(args.model, device="cpu")
    except Exception as exc:  # noqa: BLE001 (a zip that is not a QMIX model)
        return fail(f"{args.model}: cannot load a QMIX model ({type(exc).__name__}: {exc}).")
    obs_space: Any = model.observation_space  # the adapter's Dict space
    n_agents = int(obs_space["obs"].shape[0])
    env_kwargs = None
    if args.env.startswith("simple_spread"):
        env_kwargs = {"N": args.n_agents or n_agents}
    try:
        env = make_ma_vec_env(args.env, n_envs=1, seed=args.seed, env_kwargs=env_kwargs)
    except (ValueError, TypeError) as exc:
        return fail(str(exc))
    env_space: Any = env.observation_space
    if env_space["obs"].shape != obs_space["obs"].shape:
        return fail(
            f"the env's observations {env_space['obs'].shape} do not match the model's "
            f"{obs_space['obs'].shape} (agents, features). Fix: --env / --n-agents as in training."
        )
    mean, std = mean_return(model, env, args.episodes)
    print(f"QMIX: team return {mean:.2f} ± {std:.2f} over {args.episodes} episodes of {args.env}")

    policy = UncertaintyGatedPolicy(model)
    if args.expert is not None:
        if model.ensemble is None:
            print("note: the model has no mixer ensemble (ensemble_size=1), its uncertainty is 0: the expert never acts")
        try:
            llm_kwargs = {k: v for k, v in (("mode", args.expert_mode), ("adapter", args.adapter)) if v is not None}
            planner = make_planner(ExpertSettings(args.expert, llm_kwargs if args.expert == "llm" else {}), seed=args.seed)
        except ImportError as exc:
            print(f"sb3-qmix eval: error: {exc}", file=sys.stderr)
            return 1
        policy = UncertaintyGatedPolicy(model, planner, args.threshold)
        env.seed(args.seed)
        mean, std = mean_return(policy, env, args.episodes)
        print(
            f"QMIX + {args.expert} expert above uncertainty {args.threshold:g}: team return {mean:.2f} ± {std:.2f}, "
            f"expert acted at {policy.expert_rate:.1%} of the steps"
        )
    env.close()
    if args.render:
        try:
            recording = record_episode_gif(policy, args.env, args.render, env_kwargs=env_kwargs, seed=args.seed, fps=args.fps)
        except ImportError as exc:
            print(f"sb3-qmix eval: error: {exc}", file=sys.stderr)
            return 1
        except ValueError as exc:
            return fail(str(exc))
        print(
            f"wrote {recording.path}: {recording.n_frames} frames, team return {recording.team_return:.2f}, "
            f"expert steps {recording.expert_steps or 'none'}"
        )
        if recording.uncertainty and model.ensemble is not None:
            u = np.asarray(recording.uncertainty)
            p90 = np.quantile(u, 0.9)
            print(f"ensemble uncertainty in that episode: mean {u.mean():.3g}, 90th percentile {p90:.3g}, max {u.max():.3g}")
    return 0
