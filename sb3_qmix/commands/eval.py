"""``sb3-qmix eval``: evaluate a saved model on the PettingZoo env, optionally with an expert, and render a GIF."""

from __future__ import annotations

import argparse
import os
import sys
from typing import Any

from sb3_qmix.experiments.settings import PLANNERS

DEFAULT_ENV = "simple_spread_v3"
RUN_CONFIG = "config.yaml"  # the config the benchmark runner keeps next to each run's model.zip


def saved_env(model_path: str) -> tuple[str, dict[str, Any], str] | None:
    """The env a model was trained on, read from the run's ``config.yaml`` next to it.

    Models built from an env name record it themselves (``QMIX.env_name``), which eval reads when
    there is no such file; the benchmark runner's run folders have one.

    :param model_path: the model.zip.
    :return: ``(env name, env kwargs, config path)``, or ``None`` without such a file.
    """
    from sb3_qmix.experiments.yaml_io import read_yaml

    path = os.path.join(os.path.dirname(os.path.abspath(model_path)), RUN_CONFIG)
    data = read_yaml(path) if os.path.isfile(path) else None
    if not isinstance(data, dict) or not isinstance(data.get("env"), str):
        return None
    return data["env"], dict(data.get("env_kwargs") or {}), path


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
        "writes one episode (rgb_array frames of mpe2, RWARE or LBF) as a GIF, the expert's steps marked with a red "
        "border.",
    )
    parser.add_argument("model", metavar="MODEL.zip", help="a model saved by `sb3-qmix train` / `benchmark`")
    parser.add_argument(
        "--env", default=None,
        help=f"mpe2 name, built-in name, package.module:factory or module:gym_id (e.g. rware:rware-tiny-2ag-v2); "
        f"default: the env and env_kwargs of the {RUN_CONFIG} next to MODEL.zip (benchmark runs), else {DEFAULT_ENV}",
    )  # fmt: skip
    parser.add_argument("--n-agents", type=int, default=None, help="N for simple_spread (default: the model's)")
    parser.add_argument("--episodes", type=int, default=10, help="evaluation episodes")
    parser.add_argument("--seed", type=int, default=10_000, help="seed of the evaluation env")
    parser.add_argument("--render", default=None, metavar="OUT.gif", help="write one episode as a GIF")
    parser.add_argument("--fps", type=float, default=5.0, help="GIF frames per second")
    parser.add_argument("--render-steps", type=int, default=None, metavar="N",
                        help="record at most N steps of the episode (default: all of it)")  # fmt: skip
    parser.add_argument("--expert", choices=list(PLANNERS), default=None,
                        help="expert planner standing by, built for the env (lbf and rware for those grid envs)")  # fmt: skip
    parser.add_argument("--threshold", type=float, default=None, help="uncertainty above which the expert acts")
    parser.add_argument("--expert-mode", choices=("actions", "allocate"), default=None,
                        help="llm expert: pick moves (actions) or allocate landmarks that A* reaches (allocate); "
                        "default: the adapter's mode, else actions")  # fmt: skip
    parser.add_argument("--adapter", default=None, help="llm expert: a LoRA adapter folder from `sb3-qmix finetune`")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.set_defaults(func=run)
    return parser


class EvalError(Exception):
    """A bad input of ``sb3-qmix eval``: the message says what and how to fix it.

    :param message: the message.
    :param code: the exit code (2: bad input, 1: a missing package or display).
    """

    def __init__(self, message: str, code: int = 2) -> None:
        super().__init__(message)
        self.code = code


def run(args: argparse.Namespace) -> int:
    """Evaluate.

    :param args: parsed arguments.
    :return: exit code (2: bad input, 1: a missing package or display).
    """
    try:
        _check_args(args)
        import torch as th

        th.set_num_threads(args.threads)
        model = _load_model(args.model)
        env, env_name, env_kwargs = _make_env(args, model)
        _evaluate(args, model, env, env_name, env_kwargs)
    except EvalError as exc:
        print(f"sb3-qmix eval: error: {exc}", file=sys.stderr)
        return exc.code
    return 0


def _check_args(args: argparse.Namespace) -> None:
    if not os.path.isfile(args.model):
        raise EvalError(f"{args.model}: no such file. Fix: give a model.zip saved by `sb3-qmix train` or `benchmark`.")
    if args.expert is not None and args.threshold is None:
        raise EvalError("--expert needs --threshold (the uncertainty above which the expert acts; eval prints the model's).")
    if args.episodes < 1 or args.fps <= 0 or (args.render_steps is not None and args.render_steps < 1):
        raise EvalError("--episodes and --render-steps must be >= 1 and --fps > 0.")


def _load_model(path: str) -> Any:
    from sb3_qmix.qmix import QMIX

    try:
        return QMIX.load(path, device="cpu")
    except Exception as exc:  # noqa: BLE001 (a zip that is not a QMIX model)
        raise EvalError(f"{path}: cannot load a QMIX model ({type(exc).__name__}: {exc}).") from None


def _make_env(args: argparse.Namespace, model: Any) -> tuple[Any, str, dict[str, Any]]:
    """The evaluation env: ``--env``, else the run's ``config.yaml``, else the env the model recorded, else the
    default; checked against the model.

    :return: the env (one slot), its name and kwargs.
    """
    from sb3_qmix.envs import make_ma_vec_env
    from sb3_qmix.envs.mpe2_versions import is_simple_spread

    obs_space: Any = model.observation_space  # the adapter's Dict space
    n_agents, obs_dim = (int(n) for n in obs_space["obs"].shape)
    n_actions = int(obs_space["action_mask"].shape[1])
    saved = saved_env(args.model) if args.env is None else None
    recorded = getattr(model, "env_name", None)  # QMIX(env=name) records it in the model since issue 22
    if saved is None and args.env is None and isinstance(recorded, str):
        saved = (recorded, dict(getattr(model, "env_kwargs", None) or {}), "the model")
    env_name, env_kwargs = (saved[0], saved[1]) if saved else (args.env or DEFAULT_ENV, {})
    if saved:
        print(f"env {env_name}{f' {env_kwargs}' if env_kwargs else ''} (from {saved[2]})")
    if is_simple_spread(env_name):
        env_kwargs["N"] = args.n_agents or env_kwargs.get("N", n_agents)
    try:
        # the env itself, never a batched port (it also renders)
        env = make_ma_vec_env(env_name, n_envs=1, seed=args.seed, env_kwargs=env_kwargs, vectorized=False)
    except (ValueError, TypeError) as exc:
        raise EvalError(str(exc)) from None
    env_space: Any = env.observation_space
    for key, what in (("obs", "observations"), ("action_mask", "actions")):
        if env_space[key].shape != obs_space[key].shape:
            env.close()
            model_has = f"the model has {n_agents} agents, {obs_dim} observation features and {n_actions} actions"
            if args.n_agents is not None and args.n_agents != n_agents:
                fix = f"--n-agents {n_agents} ({model_has}; --n-agents asked for {args.n_agents})"
            elif args.env is None and saved is None:  # nothing said which env: the default was a guess
                fix = (
                    f"--env as in training, with --n-agents {n_agents} for simple_spread ({model_has}; {env_name} is "
                    f"only the default: the model does not record its env and there is no {RUN_CONFIG} next to it)"
                )
            else:
                fix = f"--env / --n-agents as in training ({model_has})"
            raise EvalError(
                f"the {env_name} env's {what} {env_space[key].shape} do not match the model's {obs_space[key].shape} "
                f"(agents, {'features' if key == 'obs' else 'actions'}). Fix: {fix}."
            )
    return env, env_name, env_kwargs


def _make_expert(args: argparse.Namespace, env: Any, env_name: str) -> Any:
    """The ``--expert`` planner, built for the env before any episode (a planner for another env fails at once)."""
    from sb3_qmix.experiments.build import make_planner
    from sb3_qmix.experiments.config import ExpertSettings

    if args.expert is None:
        return None
    llm_kwargs = {k: v for k, v in (("mode", args.expert_mode), ("adapter", args.adapter)) if v is not None}
    settings = ExpertSettings(args.expert, llm_kwargs if args.expert == "llm" else {})
    try:
        return make_planner(settings, seed=args.seed, env=env)  # the task adapter is the env's
    except ImportError as exc:
        env.close()
        raise EvalError(str(exc), code=1) from None
    except (TypeError, ValueError) as exc:
        env.close()
        raise EvalError(f"--expert {args.expert} cannot plan for {env_name}: {exc}") from None


def _evaluate(args: argparse.Namespace, model: Any, env: Any, env_name: str, env_kwargs: dict[str, Any]) -> None:
    """Print the model's return, with the expert's when there is one, then render ``--render``."""
    from sb3_qmix.experiments.evaluation import mean_return
    from sb3_qmix.experiments.rendering import UncertaintyGatedPolicy

    planner = _make_expert(args, env, env_name)
    mean, std = mean_return(model, env, args.episodes)
    print(f"QMIX: team return {mean:.2f} ± {std:.2f} over {args.episodes} episodes of {env_name}")
    policy = UncertaintyGatedPolicy(model)
    if planner is not None:
        if model.ensemble is None:
            print("note: the model has no mixer ensemble (ensemble_size=1), its uncertainty is 0: the expert never acts")
        policy = UncertaintyGatedPolicy(model, planner, args.threshold)
        env.seed(args.seed)
        mean, std = mean_return(policy, env, args.episodes)
        print(
            f"QMIX + {args.expert} expert above uncertainty {args.threshold:g}: team return {mean:.2f} ± {std:.2f}, "
            f"expert acted at {policy.expert_rate:.1%} of the steps"
        )
    env.close()
    if args.render:
        _render(args, model, policy, env_name, env_kwargs)


def _render(args: argparse.Namespace, model: Any, policy: Any, env_name: str, env_kwargs: dict[str, Any]) -> None:
    """Write one episode as a GIF and print the ensemble uncertainty it saw."""
    import numpy as np

    from sb3_qmix.experiments.rendering import record_episode_gif

    steps = {} if args.render_steps is None else {"max_steps": args.render_steps}
    try:
        recording = record_episode_gif(
            policy, env_name, args.render, env_kwargs=env_kwargs, seed=args.seed, fps=args.fps, **steps
        )
    except (ImportError, RuntimeError) as exc:  # no Pillow, or no display / EGL to draw with
        raise EvalError(str(exc), code=1) from None
    except ValueError as exc:
        raise EvalError(str(exc)) from None
    print(
        f"wrote {recording.path}: {recording.n_frames} frames, team return {recording.team_return:.2f}, "
        f"expert steps {recording.expert_steps or 'none'}"
    )
    if recording.uncertainty and model.ensemble is not None:
        u = np.asarray(recording.uncertainty)
        p50, p80, p90 = np.quantile(u, [0.5, 0.8, 0.9])
        print(
            f"ensemble uncertainty in that episode: mean {u.mean():.3g}, percentiles 50/80/90 "
            f"{p50:.3g} / {p80:.3g} / {p90:.3g}, max {u.max():.3g}"
        )
