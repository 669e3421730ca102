"""Can QMIX's agent network represent the LBF expert? Behaviour cloning of ``LbfPlanner``'s actions.

    python benchmarks/lbf_bc_probe.py --env lbforaging:Foraging-8x8-2p-2f-coop-v3 --steps 1500
    python benchmarks/lbf_bc_probe.py --env lbforaging:Foraging-15x15-4p-4f-v3 --env-kwargs '{"max_num_food": 5}'

The expert arm's DQfD margin loss only teaches what the agent network can fit. This rolls out
``LbfPlanner`` on 8 ``VecLbf`` envs (each agent's action replaced by a random one with
probability ``--explore``, so off-expert states are in the data too), then trains QMIX's
feed-forward agent network (``MlpAgent``: two hidden layers over the observation plus a one-hot
agent id) on 80% of the agent-steps and scores its argmax on the other 20%:

- ``exact``: the share that is the expert's own move;
- ``tied``: the share that is one of its ties, the moves as good as the planned one
  (:meth:`LbfPlanner.predict_with_ties <sb3_qmix.planners.grid.GridPlanner.predict_with_ties>`).

Two losses: cross-entropy on the expert's move (what the margin on one label teaches) and on the
set of its ties (``-log`` of their summed probability: what a margin over the ties teaches).
``--egocentric`` also tries the observation with every (row, col) made relative to the agent's cell.
``--eval-episodes K`` also plays each raw-observation clone greedily on lbforaging itself (seeds
from 10,000, as the runner's final evaluation): the return pure imitation reaches.
``--oracle-allocation`` also trains (and, with ``--eval-episodes``, plays) a clone whose input adds
the expert's own allocation for the agent, asked of the planner at every step: its target cell
and its item, relative to the agent's cell. What that clone gains over the raw one is what the
allocation (which agent serves which item) costs the decentralised agents; what it still misses
is the rest (paths around the others, timing the loads).
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch as th
from common import expert_rollouts

from sb3_qmix import QMIX
from sb3_qmix.envs import make_ma_vec_env
from sb3_qmix.experiments.evaluation import mean_return
from sb3_qmix.planners import LbfPlanner
from sb3_qmix.qmix.agents import AgentNetwork, MlpAgent


def egocentric(obs: np.ndarray, n_food: int) -> np.ndarray:
    """LBF observations (food triples, then the agent's own, then the others') relative to the agent's cell."""
    triples = obs.reshape(*obs.shape[:2], -1, 3)
    present = (triples[..., 2:3] > 0).astype(obs.dtype)
    own = triples[:, :, n_food : n_food + 1, :2]
    return np.concatenate([(triples[..., :2] - own) * present, triples[..., 2:3], present], -1).reshape(*obs.shape[:2], -1)


class AllocationOracle:
    """``LbfPlanner`` that also tells each agent its part of the allocation, as features.

    :meth:`plan` gives the planner's actions and ties and, per agent, its target cell and item
    relative to its own cell and whether it has an item; :meth:`predict_with_ties` keeps those
    features in ``recorded``, so ``expert_rollouts`` collects them beside the observations.
    """

    n_features = 5

    def __init__(self, planner: LbfPlanner) -> None:
        self.planner = planner
        self.recorded: list[np.ndarray] = []

    def plan(self, observation: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:return: actions ``(E, N)``, ties ``(E, N, A)`` and allocation features ``(E, N, 5)``"""
        states, masks = observation["state"], observation["action_mask"]
        actions, ties, features = [], [], []
        for state, mask in zip(states, masks, strict=True):
            act, info = self.planner.plan_env(state, mask)
            world = self.planner.task.parse_state(state, mask.shape[0])
            feats = np.zeros((mask.shape[0], self.n_features), dtype=np.float32)
            for i, (food, cell) in enumerate(zip(info["food"], info["targets"], strict=True)):
                row, col = world.pos[i]
                feats[i, :2] = np.array(divmod(int(cell), world.n_cols)) - (row, col)
                if food >= 0:
                    feats[i, 2:4] = world.food[food, :2] - (row, col)
                    feats[i, 4] = 1.0
            actions.append(act)
            ties.append(info["ties"])
            features.append(feats)
        return np.stack(actions).astype(np.int64), np.stack(ties), np.stack(features)

    def predict_with_ties(self, observation: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """The planner's actions and ties; the step's allocation features are kept in ``recorded``."""
        actions, ties, features = self.plan(observation)
        self.recorded.append(features)
        return actions, ties


class OracleClone:
    """A clone trained on observation + allocation features, played greedily with SB3's ``predict``."""

    def __init__(self, net: AgentNetwork, oracle: AllocationOracle) -> None:
        self.net, self.oracle = net, oracle

    def predict(self, observation: dict[str, np.ndarray], state: object = None, episode_start: object = None,
                deterministic: bool = True) -> tuple[np.ndarray, None]:  # fmt: skip
        features = self.oracle.plan(observation)[2]
        x = th.tensor(np.concatenate([observation["obs"], features], -1), dtype=th.float32)
        with th.no_grad():
            q = self.net(x)[0].masked_fill(~th.tensor(observation["action_mask"], dtype=th.bool), -th.inf)
        return q.argmax(-1).numpy(), None


def held_out_accuracy(
    net: AgentNetwork, features: np.ndarray, actions: np.ndarray, ties: np.ndarray, updates: int, seed: int, loss: str
) -> tuple[float, float]:
    """Train the agent network ``net`` on 80% of the agent-steps with ``loss`` (``"exact"`` or ``"tied"``).

    :return: held-out accuracy on the expert's move and on its ties
    """
    S, N = features.shape[:2]
    n_actions = ties.shape[-1]
    x, y, good = th.tensor(features, dtype=th.float32), th.tensor(actions), th.tensor(ties)
    perm = th.randperm(S, generator=th.Generator().manual_seed(seed))
    train, test = perm[: int(0.8 * S)], perm[int(0.8 * S) :]
    optimizer = th.optim.Adam(net.parameters(), lr=1e-3)
    for _ in range(updates):
        batch = train[th.randint(len(train), (256 // N,))]
        logits = net(x[batch])[0]  # (b, N, A)
        if loss == "exact":
            value = th.nn.functional.cross_entropy(logits.reshape(-1, n_actions), y[batch].reshape(-1))
        else:
            log_p = logits.log_softmax(-1)
            value = -th.logsumexp(log_p.masked_fill(~good[batch], -th.inf), -1).mean()
        optimizer.zero_grad()
        value.backward()
        optimizer.step()
    with th.no_grad():
        chosen = net(x[test])[0].argmax(-1)  # (b, N)
        exact = float((chosen == y[test]).float().mean())
        tied = float(good[test].gather(-1, chosen.unsqueeze(-1)).float().mean())
    return exact, tied


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="lbforaging:Foraging-8x8-2p-2f-coop-v3")
    parser.add_argument("--env-kwargs", default="{}", help="the gym id's keyword arguments as JSON")
    parser.add_argument("--steps", type=int, default=2500, help="vector steps of 8 envs to collect")
    parser.add_argument("--explore", type=float, default=0.1)
    parser.add_argument("--widths", type=int, nargs="+", default=[64, 256], help="hidden widths (QMIX's agent: 64)")
    parser.add_argument("--updates", type=int, default=4000, help="Adam updates of 256 agent-steps")
    parser.add_argument("--losses", nargs="+", default=["exact", "tied"], choices=["exact", "tied"])
    parser.add_argument("--egocentric", action="store_true")
    parser.add_argument("--oracle-allocation", action="store_true", help="also a clone told the expert's allocation")
    parser.add_argument("--eval-episodes", type=int, default=0, help="greedy episodes of each raw clone (0: none)")
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args()
    th.set_num_threads(1)
    env_kwargs = json.loads(args.env_kwargs)
    env = make_ma_vec_env(args.env, n_envs=8, seed=args.seed, env_kwargs=env_kwargs)
    oracle = AllocationOracle(LbfPlanner(env))
    obs, actions, ties = expert_rollouts(env, oracle, 8 * args.steps, args.explore, args.seed)
    allocation = np.concatenate(oracle.recorded)[: len(obs)]
    env.close()
    n_food = (obs.shape[-1] // 3) - obs.shape[1]
    print(f"{args.env} {env_kwargs}: {actions.size} agent-steps; torch CPU capability {th.backends.cpu.get_cpu_capability()}")
    print(f"expert action shares: {np.round(np.bincount(actions.reshape(-1), minlength=6) / actions.size, 3).tolist()}")
    print(f"agent-steps with a tie: {(ties.sum(-1) > 1).mean():.3f}; mean tied moves {ties.sum(-1).mean():.2f}")
    variants = [("raw", obs)] + ([("egocentric", egocentric(obs, n_food))] if args.egocentric else [])
    if args.oracle_allocation:
        variants.append(("oracle-allocation", np.concatenate([obs, allocation], -1)))
    eval_env = make_ma_vec_env(args.env, n_envs=1, seed=10_000, env_kwargs=env_kwargs, vectorized=False)
    for name, features in variants:
        for width in args.widths:
            for loss in args.losses:
                th.manual_seed(args.seed)
                if name == "raw":  # QMIX's own agent network (feed-forward, this width): the clone can play
                    model = QMIX("MlpPolicy", eval_env, seed=args.seed, policy_kwargs=dict(hidden_dim=width))
                    net: AgentNetwork = model.policy.agent_net
                else:  # the same network on the transformed observation
                    net = MlpAgent(features.shape[-1], features.shape[1], ties.shape[-1], hidden_dim=width)
                exact, tied = held_out_accuracy(net, features, actions, ties, args.updates, args.seed, loss)
                played = ""
                if args.eval_episodes and name != "egocentric":  # (lbforaging gives no egocentric observation)
                    if name == "raw":
                        model.policy.set_training_mode(False)
                        player: object = model
                    else:
                        player = OracleClone(net, AllocationOracle(LbfPlanner(eval_env)))
                    mean, std = mean_return(player, eval_env, args.eval_episodes)
                    played = f"; greedy return {mean:.3f} +- {std:.3f} over {args.eval_episodes} episodes"
                print(
                    f"{name} observation, MlpAgent {width}, {loss} loss: held-out accuracy {exact:.3f} on the expert's "
                    f"move, {tied:.3f} on its ties, after {args.updates} updates{played}",
                    flush=True,
                )
    if args.eval_episodes:
        mean, std = mean_return(LbfPlanner(eval_env), eval_env, args.eval_episodes)
        print(f"the expert itself: {mean:.3f} +- {std:.3f} over {args.eval_episodes} episodes")
    eval_env.close()


if __name__ == "__main__":
    main()
