"""``sb3-qmix train``: train QMIX, report the final evaluation beside baselines, save the model."""

from __future__ import annotations

import argparse
import os
import sys
import time
from typing import Any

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
        "episodes of the env itself: mpe2's, not the batched VecSimpleSpread port, or the gymnasium env of a "
        "module:gym_id; beside a random policy and, on simple_spread, the scripted Hungarian one), save the model. "
        "Without CONFIG the built-in config is used (AttnPolicy, simple_spread N=3, 200k steps); a CONFIG.yaml "
        "(see examples/configs/) replaces it, and the flags below override either. The evaluation curve goes "
        "to LOG_DIR/eval.csv.",
    )
    parser.add_argument("config", nargs="?", default=None, metavar="CONFIG.yaml", help="experiment config (YAML)")
    parser.add_argument(
        "--env", default=None,
        help="mpe2 name, built-in name, package.module:factory, or module:gym_id for a gymnasium multi-agent env "
        "(e.g. lbforaging:Foraging-8x8-2p-2f-coop-v3, rware:rware-tiny-2ag-v2)",
    )  # fmt: skip
    parser.add_argument("--n-agents", type=int, default=None, help="N for simple_spread (default 3)")
    parser.add_argument("--policy", default=None, choices=POLICIES, help="agent network (built-in config: AttnPolicy)")
    parser.add_argument("--total-timesteps", type=int, default=None, help="env steps (built-in config: 200000)")
    parser.add_argument("--seed", type=int, default=None, help="random seed (built-in config: 0)")
    parser.add_argument(
        "--log-dir", default="runs/qmix",
        help="where model.zip, eval.csv and TensorBoard logs (if tensorboard is installed) go; a model.zip there is replaced",
    )  # fmt: skip
    parser.add_argument("--eval-episodes", type=int, default=None, help="episodes of the final evaluation (default 100)")
    parser.add_argument("--eval-freq", type=int, default=None, help="env steps between points of eval.csv (0: no curve)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (1 is fastest for these small nets)")
    parser.add_argument(
        "--progress", action="store_true",
        help="show a progress bar and one line per evaluation (the rollout/ tables then go to TensorBoard only)",
    )  # fmt: skip
    parser.add_argument(
        "--set", nargs="+", default=[], metavar="KEY=VALUE", dest="overrides",
        help="override config entries, e.g. algorithm.learning_rate=5e-4 policy_kwargs.embed_dim=64",
    )  # fmt: skip
    parser.set_defaults(func=run)
    return parser


def _set(data: dict[str, Any], dotted: str, value: Any) -> None:
    keys = dotted.split(".")
    node = data
    for key in keys[:-1]:
        if not isinstance(node.get(key), dict):
            node[key] = {}
        node = node[key]
    node[keys[-1]] = value


def build_config(args: argparse.Namespace) -> Any:
    """The config of a ``train`` call: CONFIG (or the built-in one) with the flags applied.

    :param args: parsed arguments.
    :return: the validated :class:`~sb3_qmix.experiments.config.ExperimentConfig`.
    :raises ConfigError: on a bad file, key or value.
    """
    from sb3_qmix.experiments.config import ConfigError, config_from_dict, load_config, parse_value

    base = load_config(args.config)
    data = base.to_dict()
    if args.env is not None and args.env != data["env"]:
        data["env"], data["env_kwargs"] = args.env, {}  # the old env's kwargs do not apply
    if args.n_agents is not None and data["env"].startswith("simple_spread"):
        data["env_kwargs"]["N"] = args.n_agents
    for flag, key in (("policy", "policy"), ("total_timesteps", "total_timesteps"), ("seed", "seed")):
        if getattr(args, flag) is not None:
            data[key] = getattr(args, flag)
    if args.eval_episodes is not None:
        data["eval"]["final_episodes"] = args.eval_episodes
    if args.eval_freq is not None:
        data["eval"]["freq"] = args.eval_freq
    for item in args.overrides:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ConfigError(f"--set {item!r}: expected KEY=VALUE, e.g. algorithm.learning_rate=5e-4.")
        _set(data, key, parse_value(value))
    label = str(args.config) if args.config else "built-in config"
    config = config_from_dict(data, f"{label} (with command-line options)")
    config.source = base.source
    return config


def _quiet_logger(model: Any, tensorboard_log: str | None, progress: bool, total_timesteps: int) -> int:
    """Give ``model`` a logger whose terminal output fits a screen; return the ``log_interval`` to train with.

    With a progress bar, the ``rollout/`` tables go to TensorBoard only (every 100 episodes);
    without one, about 10 tables are printed over the run.
    """
    from stable_baselines3.common.logger import HumanOutputFormat
    from stable_baselines3.common.utils import configure_logger

    if progress:
        logger = configure_logger(model.verbose, tensorboard_log, "QMIX", reset_num_timesteps=True)
        logger.output_formats = [f for f in logger.output_formats if not isinstance(f, HumanOutputFormat)]
        model.set_logger(logger)
        return 100
    episodes = total_timesteps // max(int(model.max_episode_length or 1), 1)
    return max(episodes // 10, 1)


def _learn(model: Any, total_timesteps: int, callbacks: list[Any], progress: bool, log_interval: int) -> bool:
    """Train, stopping cleanly on Ctrl-C (the progress bar is closed, the caller saves the model).

    :param model: the model.
    :param total_timesteps: env steps.
    :param callbacks: the run's callbacks.
    :param progress: show a progress bar (SB3's ``ProgressBarCallback``).
    :param log_interval: episodes between ``rollout/`` logs.
    :return: ``False`` when Ctrl-C stopped the training.
    """
    from stable_baselines3.common.callbacks import CallbackList, ProgressBarCallback

    bar = ProgressBarCallback() if progress else None
    try:
        model.learn(total_timesteps, callback=CallbackList([*callbacks, *([bar] if bar else [])]), log_interval=log_interval)
    except KeyboardInterrupt:
        if bar is not None and hasattr(bar, "pbar"):
            bar.pbar.close()  # an open bar fails at interpreter exit
        return False
    return True


def run(args: argparse.Namespace) -> int:
    """Run the training job.

    Ctrl-C stops the training, saves the model to ``LOG_DIR/model.zip`` and says so (as
    rl-baselines3-zoo does); the final evaluation is skipped.

    :param args: parsed arguments.
    :return: exit code (2: bad config, 130: interrupted, the model saved).
    """
    from sb3_qmix.experiments.config import ConfigError

    try:
        config = build_config(args)
    except ConfigError as exc:
        print(f"sb3-qmix train: error: {exc}", file=sys.stderr)
        return 2

    import torch as th
    from stable_baselines3.common.callbacks import BaseCallback

    from sb3_qmix.experiments.build import make_expert_callback, make_model

    th.set_num_threads(args.threads)
    path, tensorboard_log = _prepare_log_dir(args.log_dir)
    try:
        expert = make_expert_callback(config, verbose=1)
    except ConfigError as exc:
        print(f"sb3-qmix train: error: {exc}", file=sys.stderr)
        return 2
    model = make_model(config, tensorboard_log=tensorboard_log, verbose=1)
    callbacks: list[BaseCallback] = [expert] if expert is not None else []
    curve_path = os.path.join(args.log_dir, "eval.csv")
    curve = _curve_callback(config, curve_path, expert)
    if curve is not None:
        callbacks.append(curve)
    expert_text = f" with the {config.expert.planner} expert" if config.expert is not None else ""
    print(
        f"Training QMIX {config.policy} on {config.env} for {config.total_timesteps} steps ({model.n_envs} envs){expert_text}"
    )
    interval = _quiet_logger(model, tensorboard_log, args.progress, config.total_timesteps)
    start = time.perf_counter()
    if not _learn(model, config.total_timesteps, callbacks, args.progress, interval):
        model.save(path)
        print(
            f"\nInterrupted at step {model.num_timesteps} of {config.total_timesteps}: model saved to {path} "
            f"(evaluate it: sb3-qmix eval {path}).",
            flush=True,
        )
        return 130
    seconds = time.perf_counter() - start
    curve_seconds = seconds - curve.train_time if curve is not None else 0.0
    seconds -= curve_seconds  # training throughput, without the evaluation curve's episodes
    model.save(path)
    _report(config, model, expert, seconds)
    print(f"Model saved to {path}")
    if curve is not None:
        print(f"Evaluation curve in {curve_path} ({len(curve.rows)} points, {curve_seconds:.0f} s of evaluation)")
    return 0


def _prepare_log_dir(log_dir: str) -> tuple[str, str | None]:
    """Create the log folder, say when its model.zip is replaced and when TensorBoard is missing.

    :return: the model's path and the TensorBoard folder (``None`` without TensorBoard).
    """
    from sb3_qmix.experiments.tensorboard import TENSORBOARD_MISSING, tensorboard_available

    os.makedirs(log_dir, exist_ok=True)
    path = os.path.join(log_dir, "model.zip")
    if os.path.exists(path):
        print(f"Note: {path} exists and is replaced at the end of this run. Fix: pass another --log-dir to keep it.")
    tensorboard_log: str | None = log_dir
    if not tensorboard_available():
        print(TENSORBOARD_MISSING)
        tensorboard_log = None
    return path, tensorboard_log


def _curve_callback(config: Any, curve_path: str, expert: Any) -> Any:
    """Build the callback writing the evaluation curve to ``curve_path`` (``None`` where ``eval.freq`` is 0)."""
    from sb3_qmix.experiments.build import make_eval_env
    from sb3_qmix.experiments.evaluation import EvalCurveCallback

    if not config.eval.freq > 0:
        return None
    if os.path.exists(curve_path):
        os.remove(curve_path)  # a new run: not the curve of an earlier one
    return EvalCurveCallback(
        make_eval_env(config), config.eval.freq, config.eval.episodes, csv_path=curve_path,
        eval_seed=config.eval.seed, expert_callback=expert, deterministic=config.eval.deterministic,
        verbose=1, print_table=False,
    )  # fmt: skip


def _report(config: Any, model: Any, expert: Any, seconds: float) -> None:
    """Evaluate the model beside the random and scripted policies; print them with the throughput and query rate."""
    from sb3_qmix.experiments.build import make_eval_env
    from sb3_qmix.experiments.evaluation import mean_return, scripted_reference
    from sb3_qmix.planners import RandomPlanner

    # Evaluate on the env itself (PettingZoo, not the vectorized port), the same seeds for every policy.
    episodes = config.eval.final_episodes

    def score(policy: Any) -> tuple[float, float]:
        return mean_return(policy, make_eval_env(config), episodes)

    rows = [("QMIX", *score(model)), ("uniform random", *score(RandomPlanner(config.seed)))]
    scripted = scripted_reference(config.env)
    if scripted is not None:  # the Hungarian policy on simple_spread, the grid experts on RWARE and LBF
        rows.append((scripted[0], *score(scripted[1])))
    steps = config.total_timesteps
    print(f"\nTrained {steps} steps in {seconds:.0f} s ({steps / seconds:.0f} steps/s)")
    if expert is not None:
        print(f"Expert queries: {expert.n_queries} of {expert.n_steps} env steps (rate {expert.query_rate:.3f})")
    print(f"Final evaluation, team return over {episodes} episodes:")
    for name, mean, std in rows:
        print(f"  {name:<36} {mean:8.1f} ± {std:.1f}")
