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
from stable_baselines3.common.evaluation import evaluate_policy

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sb3_qmix import QMIX  # noqa: E402
from sb3_qmix.envs import make_ma_vec_env  # noqa: E402


class StuckCounter:
    """An ``evaluate_policy`` callback: counts the episodes that end stuck, and every action taken.

    An episode is stuck when its last ``steps`` joint actions are one and the same.
    """

    def __init__(self, n_actions: int, steps: int) -> None:
        self.steps, self.stuck, self.counts = steps, 0, np.zeros(n_actions, dtype=np.int64)
        self._joint: dict[int, list[tuple[int, ...]]] = {}

    def __call__(self, locals_: dict[str, Any], globals_: dict[str, Any]) -> None:
        i, action = locals_["i"], locals_["actions"][locals_["i"]]
        joint = self._joint.setdefault(i, [])
        joint.append(tuple(int(a) for a in action))
        self.counts += np.bincount(action, minlength=self.counts.size)
        if locals_["done"]:
            self.stuck += int(len(joint) >= self.steps and len(set(joint[-self.steps :])) == 1)
            joint.clear()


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
        counter = StuckCounter(int(env.action_space.nvec.max()), args.stuck_steps)
        returns, _ = evaluate_policy(
            model, env, args.episodes, deterministic=epsilon == 0.0, return_episode_rewards=True, callback=counter, warn=False
        )
        shares = np.round(counter.counts / counter.counts.sum(), 3).tolist()
        print(
            f"epsilon {epsilon:<5}: return {np.mean(returns):.3f} +- {np.std(returns):.3f} (std over episodes), "
            f"{counter.stuck} of {args.episodes} episodes stuck, action shares {shares}",
            flush=True,
        )


if __name__ == "__main__":
    main()
