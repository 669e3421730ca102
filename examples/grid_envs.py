"""RWARE and LBF as they come, their grid experts, and QMIX with the LBF expert.

    pip install "sb3_qmix[rware,lbf]"
    python examples/grid_envs.py --total-timesteps 50000

Builds both gymnasium multi-agent envs by ``"module:gym_id"``, plays one episode of each with its
grid expert, then trains QMIX on LBF with the expert acting where the mixer ensemble is unsure.
"""

from __future__ import annotations

import argparse

import torch

from sb3_qmix import QMIX, ExpertExplorationCallback, make_ma_vec_env
from sb3_qmix.planners import LbfPlanner, RwarePlanner


def play(env, planner) -> tuple[float, int]:
    """One episode of a one-env VecEnv with ``planner``: :return: team return and length."""
    obs = env.reset()
    total, steps = 0.0, 0
    while True:
        actions, _ = planner.predict(obs)
        obs, rewards, dones, _ = env.step(actions)
        total, steps = total + float(rewards[0]), steps + 1
        if dones[0]:
            return total, steps


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--total-timesteps", type=int, default=50_000)
    parser.add_argument("--learning-starts", type=int, default=1_000)
    parser.add_argument("--rware-steps", type=int, default=500, help="RWARE episode length (its max_steps)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    # One thread: for these small nets torch's default (a thread per core) only adds contention; on
    # 2 cores one thread is 3-9x faster (`python benchmarks/threads.py` times both settings on yours).
    torch.set_num_threads(1)

    rware = make_ma_vec_env("rware:rware-tiny-2ag-v2", seed=args.seed, env_kwargs=dict(max_steps=args.rware_steps))
    lbf = make_ma_vec_env("lbforaging:Foraging-8x8-2p-2f-coop-v3", seed=args.seed)
    for name, env in (("rware", rware), ("lbf", lbf)):
        space = env.observation_space  # both are batched ports here, VecRware and VecLbf
        print(f"{name}: obs {space['obs'].shape}, state {space['state'].shape}, "
              f"{env.get_attr('n_actions')[0]} actions, episode limit {env.get_attr('max_episode_length')[0]}")  # fmt: skip

    total, steps = play(rware, RwarePlanner(rware))
    print(f"RwarePlanner: {total:.0f} deliveries in {steps} steps")
    total, steps = play(lbf, LbfPlanner(lbf))
    print(f"LbfPlanner: return {total:.2f} in {steps} steps")

    # QMIX + the LBF expert; every callback argument spelled out.
    model = QMIX("MlpPolicy", lbf, gamma=0.9, ensemble_size=5, learning_starts=args.learning_starts, seed=args.seed)
    expert = ExpertExplorationCallback(
        LbfPlanner(lbf), uncertainty_threshold="adaptive", target_query_rate=0.2, max_query_fraction=0.3,
        plan_horizon=1, margin_loss_weight=1.0, margin=0.8,
    )  # fmt: skip
    model.learn(total_timesteps=args.total_timesteps, callback=expert)
    print(f"trained {args.total_timesteps} steps; the expert acted at {expert.n_expert_steps} of {expert.n_steps} env steps")


if __name__ == "__main__":
    main()
