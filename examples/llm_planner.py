"""A language model as expert planner, decoded under the action mask (needs the ``llm`` extra).

    python examples/llm_planner.py                         # tiny random model: offline, instant, plays at random
    python examples/llm_planner.py --model gemma-3-270m    # the offline default model (converted once, cached)
    python examples/llm_planner.py --model lmsys/vicuna-7b-v1.5 --device cuda --dtype float16

``LLMPlanner`` scores only the allowed action tokens at each agent's answer position, so every
answer is a valid joint action and the model's text is never executed.
"""

from __future__ import annotations

import argparse

from stable_baselines3.common.evaluation import evaluate_policy

from sb3_qmix.envs import make_ma_vec_env
from sb3_qmix.planners import LLMPlanner


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", default="tiny", help="'tiny' (random test model), 'gemma-3-270m', a hub id or a folder")
    parser.add_argument("--adapter", default=None, help="folder of a LoRA adapter from sb3_qmix.finetune")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--dtype", default="auto")
    parser.add_argument("--n-eval-episodes", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    if args.model == "tiny":
        from sb3_qmix.planners.llm import tiny_random_llm

        model, tokenizer = tiny_random_llm(seed=args.seed)  # built offline in memory, no download
        planner = LLMPlanner(model, tokenizer, adapter=args.adapter, device=args.device)
    else:
        planner = LLMPlanner(args.model, adapter=args.adapter, device=args.device, dtype=args.dtype)

    env = make_ma_vec_env("simple_spread_v3", seed=args.seed)
    obs = env.reset()
    print("prompt:\n" + planner.prompts_for(obs["obs"])[0].text)
    actions, _ = planner.predict(obs, deterministic=True)
    print(f"joint action {actions[0].tolist()}, answer text:\n{planner.answer_text(actions[0])}")

    mean_return, std_return = evaluate_policy(planner, env, n_eval_episodes=args.n_eval_episodes)  # type: ignore[arg-type]
    print(
        f"{planner.model_name}: mean team return {mean_return:.2f} +/- {std_return:.2f} over {args.n_eval_episodes} episodes"
    )
    print(f"queries {planner.stats['queries']}, invalid answer rate {planner.invalid_rate:.3f}")


if __name__ == "__main__":
    main()
