"""Fine-tune an LLM planner on expert rollouts with LoRA (needs the ``llm`` extra).

    python examples/finetune_planner.py                                   # tiny random model, seconds
    python examples/finetune_planner.py --model gemma-3-270m --n-samples 5000 --epochs 2

1. ``collect_expert_dataset`` rolls out ``AStarPlanner`` and writes one JSONL record per env step:
   the planning prompt and the expert's answer, exactly what ``LLMPlanner`` asks and parses.
2. ``finetune_planner`` trains a LoRA adapter (PEFT + the transformers Trainer) on the cross-entropy
   of the expert's action token at each agent's answer position.
3. ``LLMPlanner(adapter=...)`` loads the adapter and plans with it.
"""

from __future__ import annotations

import argparse
import os

from stable_baselines3.common.evaluation import evaluate_policy

from sb3_qmix.envs import make_ma_vec_env
from sb3_qmix.finetune import collect_expert_dataset, finetune_planner, read_dataset
from sb3_qmix.planners import AStarPlanner, LLMPlanner


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", default="tiny", help="'tiny' (random test model), 'gemma-3-270m', a hub id or a folder")
    parser.add_argument("--n-samples", type=int, default=200, help="expert records (env steps) to collect")
    parser.add_argument("--epochs", type=float, default=1.0)
    parser.add_argument("--max-steps", type=int, default=-1, help="stop after this many optimisation steps (-1: epochs)")
    parser.add_argument("--output-dir", default="lora-planner")
    parser.add_argument("--n-eval-episodes", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    dataset = collect_expert_dataset(
        "simple_spread_v3",
        AStarPlanner(),
        n_samples=args.n_samples,
        path=os.path.join(args.output_dir, "expert_dataset.jsonl"),
        seed=args.seed,
        progress=False,
    )
    first = read_dataset(dataset)[0]
    print(f"wrote {args.n_samples} records to {dataset}; first answer:\n{first['answer']}")

    if args.model == "tiny":
        from sb3_qmix.planners.llm import tiny_random_llm

        model, tokenizer = tiny_random_llm(seed=args.seed)
        result = finetune_planner(
            dataset, model, args.output_dir, tokenizer=tokenizer, epochs=args.epochs, max_steps=args.max_steps,
            seed=args.seed, device="cpu", progress=False,
        )  # fmt: skip
        # The adapter was trained on a model object: load it onto an identical fresh one.
        model, tokenizer = tiny_random_llm(seed=args.seed)
        planner = LLMPlanner(model, tokenizer, adapter=result.output_dir, device="cpu")
    else:
        base = None if args.model == "gemma-3-270m" else args.model
        result = finetune_planner(
            dataset, base, args.output_dir, epochs=args.epochs, max_steps=args.max_steps, seed=args.seed, progress=False
        )
        planner = LLMPlanner(adapter=result.output_dir)  # the base model is read from the adapter folder
    before, after = (f"{a:.3f}" if a is not None else "n/a" for a in (result.eval_accuracy_before, result.eval_accuracy))
    print(
        f"{result.steps} steps, train loss {result.train_loss:.3f}, held-out action accuracy {before} -> {after}; "
        f"adapter in {result.output_dir}"
    )

    env = make_ma_vec_env("simple_spread_v3", seed=args.seed + 1)
    mean_return, std_return = evaluate_policy(planner, env, n_eval_episodes=args.n_eval_episodes)  # type: ignore[arg-type]
    print(f"fine-tuned planner: mean team return {mean_return:.2f} +/- {std_return:.2f} over {args.n_eval_episodes} episodes")


if __name__ == "__main__":
    main()
