"""The ``sb3-qmix`` command line: a registry of subcommands.

A subcommand is a pair ``add_parser(subparsers) -> ArgumentParser`` / ``run(args) -> int``;
``add_parser`` sets ``func=run`` on its parser. They come from two places:

* every module of the :mod:`sb3_qmix.commands` package (``train``, ``eval``, ...), found
  automatically, so adding a command is adding a module there;
* functions decorated with :func:`register` (``collect`` and ``finetune`` below).

Heavy imports (torch models, transformers) happen inside ``run``, so ``--help`` stays fast.
Nothing in the library imports this module.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import pkgutil
import sys
from collections.abc import Callable, Sequence
from dataclasses import asdict

AddParser = Callable[[argparse._SubParsersAction], argparse.ArgumentParser]


class DefaultsHelpFormatter(argparse.HelpFormatter):
    """Append ``(default: X)`` to an option's help, unless it has no default (None, False) or names it already."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        if action.default in (None, False, [], argparse.SUPPRESS) or "default" in text.lower():
            return text
        if not action.option_strings and action.nargs not in ("?", "*"):
            return text  # a required positional has no default
        return f"{text} (default: %(default)s)"


_REGISTERED: list[AddParser] = []


def register(add_parser: AddParser) -> AddParser:
    """Add a subcommand to ``sb3-qmix`` (usable as a decorator).

    :param add_parser: adds the subcommand's parser to ``subparsers`` and sets ``func``
    :return: ``add_parser``, unchanged
    """
    _REGISTERED.append(add_parser)
    return add_parser


def _command_modules() -> list[AddParser]:
    """``add_parser`` of every module in :mod:`sb3_qmix.commands`, in name order."""
    try:
        package = importlib.import_module("sb3_qmix.commands")
    except ModuleNotFoundError:
        return []
    found = []
    for info in sorted(pkgutil.iter_modules(package.__path__), key=lambda m: m.name):
        module = importlib.import_module(f"{package.__name__}.{info.name}")
        if hasattr(module, "add_parser"):
            found.append(module.add_parser)
    return found


def build_parser() -> argparse.ArgumentParser:
    """:return: the ``sb3-qmix`` parser with every registered subcommand"""
    from sb3_qmix import __version__

    parser = argparse.ArgumentParser(
        prog="sb3-qmix",
        description="QMIX for cooperative PettingZoo environments, with A*/LLM expert planners.",
    )
    parser.add_argument("--version", action="version", version=f"sb3_qmix {__version__}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    seen: set[str] = set()
    for add_parser in _command_modules() + _REGISTERED:
        sub = add_parser(subparsers)
        sub.formatter_class = DefaultsHelpFormatter
        if sub.prog.split()[-1] in seen:
            raise RuntimeError(f"sb3-qmix subcommand {sub.prog.split()[-1]!r} is registered twice")
        seen.add(sub.prog.split()[-1])
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``sb3-qmix``.

    Ctrl-C prints one line (with the command's ``on_interrupt`` hint, when it sets one) and
    returns 130, the shell's code for an interrupted command. A closed output pipe (``sb3-qmix
    benchmark --dry-run | head``) ends the command quietly with 141, as ``SIGPIPE`` would.

    :param argv: arguments (``sys.argv[1:]`` when None)
    :return: the exit code
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "func", None) is None:
        parser.print_help(sys.stderr)
        return 2
    try:
        code = args.func(args)
    except KeyboardInterrupt:
        # One line, not a traceback; a command says how to go on through set_defaults(on_interrupt=...).
        hint = getattr(args, "on_interrupt", None)
        print(f"\nsb3-qmix {args.command}: interrupted." + (f" {hint}" if hint else ""), file=sys.stderr)
        return 130
    except BrokenPipeError:
        # The reader is gone: point stdout at /dev/null so that the flush at exit does not raise again
        # (the Python documentation's recipe for SIGPIPE).
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
    return int(code or 0)


# ---------------------------------------------------------------------------------------------
# collect: expert rollouts -> JSONL
# ---------------------------------------------------------------------------------------------


@register
def add_collect(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``collect``."""
    parser = subparsers.add_parser(
        "collect",
        help="roll out an expert planner and write prompt/answer records (JSONL) for fine-tuning",
        description="Roll out an expert (A* by default) and write one JSONL record per env step: the LLM planning "
        "prompt and the expert's answer, exactly as LLMPlanner prompts and parses them.",
    )
    parser.add_argument("-o", "--output", default="expert_dataset.jsonl", help="JSONL file to write")
    parser.add_argument("--env", default="simple_spread_v3", help="mpe2 name, built-in name or package.module:factory")
    parser.add_argument("--n-agents", type=int, default=3, help="N for simple_spread")
    parser.add_argument("--n-samples", type=int, default=1000, help="records (env steps) to write")
    parser.add_argument("--n-envs", type=int, default=1, help="envs stepped together")
    parser.add_argument("--planner", choices=("astar", "hungarian"), default="astar", help="the expert")
    parser.add_argument("--explore", type=float, default=0.1, help="probability an agent executes a random action")
    parser.add_argument("--mode", choices=("actions", "allocate"), default="actions",
                        help="actions: the expert's moves; allocate: the optimal landmark allocation")  # fmt: skip
    parser.add_argument("--scale", type=float, default=None,
                        help="prompt numbers are round(value * scale) (default: the prompt's, 100)")  # fmt: skip
    parser.add_argument("--facts", action="store_true",
                        help="allocate mode: AllocationPrompt(facts=True), which adds each conflict's sharers and "
                        "detours (format ap3); `finetune` then trains on that prompt")  # fmt: skip
    parser.add_argument("--seed", type=int, default=0, help="seed of the envs and the exploration")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    parser.set_defaults(func=run_collect)
    return parser


def run_collect(args: argparse.Namespace) -> int:
    """Run ``collect``.

    :param args: parsed arguments
    :return: exit code
    """
    from sb3_qmix.finetune import collect_expert_dataset
    from sb3_qmix.planners import AStarPlanner, HungarianPlanner
    from sb3_qmix.planners.llm import default_prompt

    planner = AStarPlanner() if args.planner == "astar" else HungarianPlanner()
    env_kwargs = {"N": args.n_agents} if args.env.startswith("simple_spread") else None
    if args.facts and args.mode != "allocate":
        raise SystemExit("--facts is a prompt of --mode allocate")
    settings = {"scale": args.scale} if args.scale is not None else {}
    prompt = default_prompt(args.mode, {**settings, "facts": True} if args.facts else settings)
    path = collect_expert_dataset(
        args.env, planner, n_samples=args.n_samples, path=args.output, seed=args.seed, mode=args.mode,
        prompt=prompt, explore=args.explore, n_envs=args.n_envs,
        env_kwargs=env_kwargs, progress=not args.no_progress,
    )  # fmt: skip
    print(f"wrote {args.n_samples} records to {path}")
    return 0


# ---------------------------------------------------------------------------------------------
# finetune: JSONL -> LoRA adapter
# ---------------------------------------------------------------------------------------------


@register
def add_finetune(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``finetune``."""
    parser = subparsers.add_parser(
        "finetune",
        help="LoRA-fine-tune an LLM planner on records from `sb3-qmix collect`",
        description="Fine-tune a LoRA adapter (PEFT + transformers Trainer; loss on the answer tokens only) and "
        "save it; load it with LLMPlanner(adapter=OUTPUT_DIR). Needs the llm extra: pip install 'sb3_qmix[llm]'.",
    )
    parser.add_argument("dataset", help="JSONL file written by `sb3-qmix collect`")
    parser.add_argument("-o", "--output-dir", default="lora-planner", help="where the adapter is saved")
    parser.add_argument("--base-model", default=None, help="hub id or folder (default: Gemma 3 270M from PyPI, offline)")
    parser.add_argument("--lora-r", type=int, default=16, help="LoRA rank (width of the low-rank update)")
    parser.add_argument("--lora-alpha", type=int, default=32, help="LoRA scaling: the update is multiplied by alpha / r")
    parser.add_argument("--lora-dropout", type=float, default=0.05, help="dropout on the LoRA input")
    parser.add_argument("--target-modules", nargs="+", default=None, help="module names (default: attention + MLP)")
    parser.add_argument("--lora-layers", type=int, default=None, help="adapt only the last K decoder layers (default: all)")
    parser.add_argument("--epochs", type=float, default=1.0, help="passes over the training records")
    parser.add_argument("--max-steps", type=int, default=-1, help="stop after this many steps (-1: use --epochs)")
    parser.add_argument("--learning-rate", type=float, default=2e-4, help="AdamW learning rate of the adapter")
    parser.add_argument("--batch-size", type=int, default=4, help="records per training step")
    parser.add_argument("--eval-fraction", type=float, default=0.1, help="records held out for evaluation")
    parser.add_argument("--eval-dataset", default=None, help="JSONL of held-out records (replaces --eval-fraction)")
    parser.add_argument(
        "--loss-on", choices=("actions", "vocab"), default="actions",
        help="cross-entropy over the allowed action tokens (the planner's choice) or the whole vocabulary",
    )  # fmt: skip
    parser.add_argument("--mode", choices=("actions", "allocate"), default=None,
                        help="the --mode the dataset was collected with (default: the records' own)")  # fmt: skip
    parser.add_argument("--scale", type=float, default=None, help="the --scale the dataset was collected with")
    parser.add_argument("--device", default=None, help="cpu, cuda, ... (default: CUDA when available)")
    parser.add_argument("--dtype", default="float32",
                        help="float32, bfloat16 (fastest on CPUs with AMX), float16, or auto "
                             "(bfloat16 where the CPU has it natively, else float32)")  # fmt: skip
    parser.add_argument("--seed", type=int, default=0, help="seed of the split, the adapter's init and the data order")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's own count)")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    parser.set_defaults(func=run_finetune)
    return parser


def run_finetune(args: argparse.Namespace) -> int:
    """Run ``finetune``.

    :param args: parsed arguments
    :return: exit code
    """
    from sb3_qmix.finetune import finetune_planner, read_dataset
    from sb3_qmix.planners.llm import default_prompt

    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    first = read_dataset(args.dataset)[0]
    mode = args.mode or str(first.get("mode", "actions"))
    # without --scale the records' own prompt settings decide (finetune_planner reads them); with it, they are kept
    settings = dict(first.get("prompt_config") or {}) if first.get("mode", "actions") == mode else {}
    prompt = default_prompt(mode, {**settings, "scale": args.scale}) if args.scale is not None else None
    result = finetune_planner(
        args.dataset, args.base_model, args.output_dir, lora_r=args.lora_r, lora_alpha=args.lora_alpha,
        lora_dropout=args.lora_dropout, target_modules=args.target_modules, lora_layers=args.lora_layers, epochs=args.epochs,
        max_steps=args.max_steps, learning_rate=args.learning_rate, batch_size=args.batch_size,
        eval_fraction=args.eval_fraction, seed=args.seed, mode=mode, prompt=prompt,
        device=args.device, dtype=args.dtype, loss_on=args.loss_on, eval_dataset=args.eval_dataset,
        progress=not args.no_progress,
    )  # fmt: skip
    print(json.dumps(asdict(result), indent=2))
    print(f"load it with: LLMPlanner(adapter={args.output_dir!r})")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
