"""Behaviour cloning on RWARE: the imitation reference for QMIX + RwarePlanner (supervised only).

    python benchmarks/rware_bc.py --expert-steps 250000 --seed 0
    python benchmarks/rware_bc.py --env rware:rware-tiny-4ag-v2 --expert-steps 250000

Collects ``--expert-steps`` env steps of ``RwarePlanner`` playing the env (on ``VecRware``), then
trains the agent network of ``QMIX("MlpPolicy", env)`` (the same network QMIX trains, its utilities
read as logits) by cross-entropy on the expert's actions, and evaluates the greedy policy on the
original rware env as the experiment runner does: 20 episodes of 500 steps, seeds from 10,000.
Prints the expert's own return on those episodes too.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch as th

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common import expert_rollouts  # noqa: E402

from sb3_qmix import QMIX  # noqa: E402
from sb3_qmix.envs import make_ma_vec_env  # noqa: E402
from sb3_qmix.experiments.evaluation import mean_return  # noqa: E402
from sb3_qmix.planners import RwarePlanner  # noqa: E402


def collect(env_id: str, steps: int, n_envs: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """:return: observations ``(S, n_agents, obs_dim)`` and the expert's actions ``(S, n_agents)``."""
    env = make_ma_vec_env(env_id, n_envs=n_envs, seed=seed)
    obs, actions, _ = expert_rollouts(env, RwarePlanner(), steps)
    env.close()
    return obs, actions


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--env", default="rware:rware-tiny-2ag-v2")
    parser.add_argument("--expert-steps", type=int, default=250_000)
    parser.add_argument("--epochs", type=int, default=10)
    parser.add_argument("--batch-size", type=int, default=1024)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--n-envs", type=int, default=16)
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--eval-seed", type=int, default=10_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    th.set_num_threads(1)
    th.manual_seed(args.seed)
    start = time.perf_counter()
    obs, actions = collect(args.env, args.expert_steps, args.n_envs, args.seed)
    collect_s = time.perf_counter() - start

    eval_env = make_ma_vec_env(args.env, n_envs=1, seed=args.eval_seed, vectorized=False)
    model = QMIX("MlpPolicy", eval_env, seed=args.seed)
    net = model.policy.agent_net
    optimizer = th.optim.Adam(net.parameters(), lr=args.lr)
    x, y = th.as_tensor(obs), th.as_tensor(actions)
    rng = np.random.default_rng(args.seed)
    start = time.perf_counter()
    for epoch in range(args.epochs):
        order = rng.permutation(len(x))
        losses = []
        for i in range(0, len(x), args.batch_size):
            idx = order[i : i + args.batch_size]
            logits, _ = net(x[idx])  # (b, n_agents, n_actions)
            loss = th.nn.functional.cross_entropy(logits.reshape(-1, logits.shape[-1]), y[idx].reshape(-1))
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            losses.append(loss.item())
        with th.no_grad():
            sample = order[:20_000]
            accuracy = (net(x[sample])[0].argmax(-1) == y[sample]).float().mean().item()
        print(f"epoch {epoch}: loss {np.mean(losses):.4f}, train accuracy {accuracy:.3f}", flush=True)
    train_s = time.perf_counter() - start
    model.policy.set_training_mode(False)
    bc_mean, bc_std = mean_return(model, eval_env, args.episodes)
    eval_env.close()
    expert_env = make_ma_vec_env(args.env, n_envs=1, seed=args.eval_seed, vectorized=False)
    expert_mean, expert_std = mean_return(RwarePlanner(), expert_env, args.episodes)
    out = {
        "env": args.env,
        "expert_steps": int(len(x)),
        "epochs": args.epochs,
        "seed": args.seed,
        "train_accuracy": round(accuracy, 3),
        "bc_return": round(bc_mean, 3),
        "bc_std": round(bc_std, 3),
        "expert_return": round(expert_mean, 3),
        "expert_std": round(expert_std, 3),
        "episodes": args.episodes,
        "collect_s": round(collect_s, 1),
        "train_s": round(train_s, 1),
        "cpu_capability": th.backends.cpu.get_cpu_capability(),
    }
    print(json.dumps(out, indent=1))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    main()
