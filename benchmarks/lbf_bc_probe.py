"""Can QMIX's agent network represent the LBF expert? Behaviour cloning of ``LbfPlanner``'s actions.

    python benchmarks/lbf_bc_probe.py --env lbforaging:Foraging-8x8-2p-2f-coop-v3 --steps 1500
    python benchmarks/lbf_bc_probe.py --env lbforaging:Foraging-15x15-4p-4f-v3 --env-kwargs '{"max_num_food": 5}'

The expert arm's DQfD margin loss only teaches what the agent network can fit. This rolls out
``LbfPlanner`` on 8 ``VecLbf`` envs (each agent's action replaced by a random one with
probability ``--explore``, so off-expert states are in the data too), then trains an MLP of the
agent network's shape (two hidden layers, the agent's observation plus a one-hot agent id) by
cross-entropy on 80% of the agent-steps and reports the share of the other 20% where its argmax
is the expert's action. ``--egocentric`` also tries the observation with every (row, col) made
relative to the agent's own cell. The accuracy counts the expert's exact move: where two moves
are equally short the expert's tie-break decides, so 100% is not the ceiling.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch as th

from sb3_qmix.envs import make_ma_vec_env
from sb3_qmix.planners import LbfPlanner


def expert_data(env_id: str, env_kwargs: dict, steps: int, explore: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """:return: observations ``(S, N, obs_dim)`` and the expert's actions ``(S, N)``, ``S = 8 * steps``"""
    env = make_ma_vec_env(env_id, n_envs=8, seed=seed, env_kwargs=env_kwargs)
    planner, rng = LbfPlanner(env), np.random.default_rng(seed)
    obs, xs, ys = env.reset(), [], []
    for _ in range(steps):
        actions, _ = planner.predict(obs)
        xs.append(obs["obs"].reshape(-1, *obs["obs"].shape[-2:]).copy())
        ys.append(actions.reshape(xs[-1].shape[:2]).copy())
        played = np.where(rng.random(actions.shape) < explore, rng.integers(0, 6, actions.shape), actions)
        obs, *_ = env.step(played)
    return np.concatenate(xs), np.concatenate(ys)


def egocentric(obs: np.ndarray, n_food: int) -> np.ndarray:
    """LBF observations (food triples, then the agent's own, then the others') relative to the agent's cell."""
    triples = obs.reshape(*obs.shape[:2], -1, 3)
    present = (triples[..., 2:3] > 0).astype(obs.dtype)
    own = triples[:, :, n_food : n_food + 1, :2]
    return np.concatenate([(triples[..., :2] - own) * present, triples[..., 2:3], present], -1).reshape(*obs.shape[:2], -1)


def held_out_accuracy(features: np.ndarray, actions: np.ndarray, width: int, updates: int, seed: int) -> float:
    """Train the MLP on 80% of the agent-steps; :return: its accuracy on the rest."""
    S, N, _ = features.shape
    x = th.tensor(np.concatenate([features, np.broadcast_to(np.eye(N), (S, N, N))], -1).reshape(S * N, -1), dtype=th.float32)
    y = th.tensor(actions.reshape(-1), dtype=th.long)
    perm = th.randperm(S * N, generator=th.Generator().manual_seed(seed))
    train, test = perm[: int(0.8 * S * N)], perm[int(0.8 * S * N) :]
    th.manual_seed(seed)
    net = th.nn.Sequential(
        th.nn.Linear(x.shape[1], width), th.nn.ReLU(), th.nn.Linear(width, width), th.nn.ReLU(), th.nn.Linear(width, 6)
    )
    optimizer = th.optim.Adam(net.parameters(), lr=1e-3)
    for _ in range(updates):
        batch = train[th.randint(len(train), (256,))]
        loss = th.nn.functional.cross_entropy(net(x[batch]), y[batch])
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    with th.no_grad():
        return float((net(x[test]).argmax(-1) == y[test]).float().mean())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="lbforaging:Foraging-8x8-2p-2f-coop-v3")
    parser.add_argument("--env-kwargs", default="{}", help="the gym id's keyword arguments as JSON")
    parser.add_argument("--steps", type=int, default=2500, help="vector steps of 8 envs to collect")
    parser.add_argument("--explore", type=float, default=0.1)
    parser.add_argument("--widths", type=int, nargs="+", default=[64, 256], help="hidden widths (QMIX's agent: 64)")
    parser.add_argument("--updates", type=int, default=4000, help="Adam updates of 256 agent-steps")
    parser.add_argument("--egocentric", action="store_true")
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args()
    th.set_num_threads(1)
    env_kwargs = json.loads(args.env_kwargs)
    obs, actions = expert_data(args.env, env_kwargs, args.steps, args.explore, args.seed)
    n_food = (obs.shape[-1] // 3) - obs.shape[1]
    print(f"{args.env} {env_kwargs}: {actions.size} agent-steps; torch CPU capability {th.backends.cpu.get_cpu_capability()}")
    print(f"expert action shares: {np.round(np.bincount(actions.reshape(-1), minlength=6) / actions.size, 3).tolist()}")
    variants = [("raw", obs)] + ([("egocentric", egocentric(obs, n_food))] if args.egocentric else [])
    for name, features in variants:
        for width in args.widths:
            acc = held_out_accuracy(features, actions, width, args.updates, args.seed)
            print(f"{name} observation, MLP {width}: held-out accuracy {acc:.3f} after {args.updates} updates", flush=True)


if __name__ == "__main__":
    main()
