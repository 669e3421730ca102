"""Does a trained model's greedy policy get stuck? Its return greedy and with a few random actions.

    python benchmarks/eval_epsilon.py runs/rware_1M/rware_qmix_expert/seed_1/model.zip
    python benchmarks/eval_epsilon.py MODEL.zip --env rware:rware-tiny-4ag-v2 --epsilons 0 0.01 0.02 0.05

A feed-forward agent that sees only its neighbourhood (RWARE's 3x3 cells) has no memory: in a state
it has seen before it takes the same action, so a greedy policy can loop where a policy with a few
random actions walks out. This evaluates the model on the original env (``vectorized=False``) as the
experiment runner does (``--episodes`` episodes, seeds from ``--seed``), greedy and then
epsilon-greedy (each agent's action uniform over its available actions with probability epsilon).
A return that rises with a small epsilon means the greedy policy loops. Beside each return it
prints how many episodes ended *stuck* (the same joint action over their last ``--stuck-steps``
steps) and the share of each action over all steps (on LBF, a LOAD share far above the expert's
10% with stuck episodes means agents wait beside items they cannot lift alone).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sb3_qmix import QMIX  # noqa: E402
from sb3_qmix.envs import make_ma_vec_env  # noqa: E402


def play(model: Any, env: Any, episodes: int, deterministic: bool, stuck_steps: int) -> tuple[np.ndarray, int, np.ndarray]:
    """Play ``episodes`` episodes of the one-env VecEnv ``env``.

    :return: the team returns, the episodes stuck at their end, and the count of each action over all steps
    """
    returns, stuck, counts = [], 0, np.zeros(env.action_space.nvec.max(), dtype=np.int64)
    for _ in range(episodes):
        obs, state, start, total, joint = env.reset(), None, np.ones(1, dtype=bool), 0.0, []
        while True:
            actions, state = model.predict(obs, state=state, episode_start=start, deterministic=deterministic)
            start = np.zeros(1, dtype=bool)
            joint.append(tuple(actions[0]))
            counts += np.bincount(actions[0], minlength=counts.size)
            obs, reward, done, _ = env.step(actions)
            total += float(reward[0])
            if done[0]:
                break
        returns.append(total)
        stuck += int(len(joint) >= stuck_steps and len(set(joint[-stuck_steps:])) == 1)
    return np.array(returns), stuck, counts


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("model", help="a saved QMIX model (model.zip)")
    parser.add_argument("--env", default=None, help="env name (default: the model's, or its run's config.yaml)")
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--seed", type=int, default=10_000, help="first evaluation seed (the runner's default)")
    parser.add_argument("--epsilons", type=float, nargs="+", default=[0.0, 0.02, 0.05])
    parser.add_argument("--env-kwargs", default=None, help="the env's keyword arguments as JSON (default: the model's)")
    parser.add_argument("--stuck-steps", type=int, default=10, help="identical joint actions that end a stuck episode")
    args = parser.parse_args()
    th.set_num_threads(1)
    model = QMIX.load(args.model)
    env_name, env_kwargs = args.env or model.env_name, model.env_kwargs
    if args.env_kwargs is not None:
        env_kwargs = json.loads(args.env_kwargs)
    run_config = Path(args.model).with_name("config.yaml")  # a run of sb3-qmix benchmark/train records its env there
    if env_name is None and run_config.exists():
        config = yaml.safe_load(run_config.read_text())
        env_name, env_kwargs = config.get("env"), config.get("env_kwargs")
    if env_name is None:
        parser.error("the model records no env name. Fix: pass --env (e.g. rware:rware-tiny-2ag-v2).")
    print(f"{args.model} on {env_name}, {args.episodes} episodes from seed {args.seed}, "
          f"torch CPU capability {th.backends.cpu.get_cpu_capability()}")  # fmt: skip
    for epsilon in args.epsilons:
        env = make_ma_vec_env(env_name, n_envs=1, seed=args.seed, env_kwargs=env_kwargs or None, vectorized=False)
        model.exploration_rate = epsilon
        returns, stuck, counts = play(model, env, args.episodes, epsilon == 0.0, args.stuck_steps)
        shares = np.round(counts / counts.sum(), 3).tolist()
        print(
            f"epsilon {epsilon:<5}: return {returns.mean():.3f} +- {returns.std():.3f} (std over episodes), "
            f"{stuck} of {args.episodes} episodes stuck, action shares {shares}",
            flush=True,
        )


if __name__ == "__main__":
    main()
