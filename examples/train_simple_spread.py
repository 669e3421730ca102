"""Train QMIX with the attention agent on mpe2 simple_spread_v3, evaluate it and save it.

    python examples/train_simple_spread.py --total-timesteps 200000

Defaults follow EPyMARL's QMIX; the tiny budgets the tests use only check that it runs.
"""

from __future__ import annotations

import argparse
import os

import torch
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_qmix import QMIX


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--total-timesteps", type=int, default=200_000, help="env steps to train for")
    parser.add_argument("--learning-starts", type=int, default=1_000, help="random steps before learning")
    parser.add_argument("--n-envs", type=int, default=None, help="envs stepped together (QMIX's default: 8)")
    parser.add_argument("--n-eval-episodes", type=int, default=10)
    parser.add_argument("--embed-dim", type=int, default=32, help="attention token width")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--save-path", default="qmix_simple_spread", help="where model.save writes (.zip added)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (one is fastest for these small nets)")
    args = parser.parse_args(argv)

    torch.set_num_threads(args.threads)  # torch's default, one per core, mostly adds contention (benchmarks/threads.py)

    # From the name "simple_spread_v3" QMIX builds the batched VecSimpleSpread (8 envs unless
    # n_envs says otherwise); AttnPolicy reads the entity layout of simple_spread from the env.
    model = QMIX(
        "AttnPolicy",
        "simple_spread_v3",
        n_envs=args.n_envs,
        learning_starts=args.learning_starts,
        policy_kwargs=dict(embed_dim=args.embed_dim, n_heads=4, n_layers=1),
        seed=args.seed,
        verbose=0,
    )
    model.learn(total_timesteps=args.total_timesteps)

    # Team return: the sum over agents of the per-agent rewards, over one 25-step episode.
    mean_return, std_return = evaluate_policy(model, model.get_env(), n_eval_episodes=args.n_eval_episodes, deterministic=True)
    print(f"mean team return over {args.n_eval_episodes} episodes: {mean_return:.2f} +/- {std_return:.2f}")

    model.save(args.save_path)
    loaded = QMIX.load(args.save_path, env="simple_spread_v3")
    print(f"saved to {os.path.abspath(args.save_path)}.zip (policy {type(loaded.policy).__name__})")

    # Acting with the loaded model on its own VecEnv: actions are (n_envs, n_agents).
    env = loaded.get_env()
    assert env is not None
    obs = env.reset()
    team_return = 0.0
    for _ in range(25):
        actions, _ = loaded.predict(obs, deterministic=True)
        obs, rewards, dones, infos = env.step(actions)
        team_return += float(rewards[0])
    print(f"loaded model: actions shape {actions.shape}, return over 25 steps {team_return:.2f}")


if __name__ == "__main__":
    main()
