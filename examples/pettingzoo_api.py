"""Act in a raw mpe2 ParallelEnv with a QMIX model: ``predict`` takes ``{agent: obs}`` dicts.

    python examples/pettingzoo_api.py --total-timesteps 20000

Given a PettingZoo observation dict (one env, no batch axis), ``QMIX.predict`` returns a
``{agent: action}`` dict for the agents present, so a trained model drops into the ordinary
PettingZoo parallel loop.
"""

from __future__ import annotations

import argparse

from sb3_qmix import QMIX
from sb3_qmix.envs import make_parallel_env


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--total-timesteps", type=int, default=20_000)
    parser.add_argument("--learning-starts", type=int, default=1_000)
    parser.add_argument("--episodes", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    # A PettingZoo ParallelEnv is wrapped in a ParallelEnvAdapter by QMIX itself.
    model = QMIX(
        "MlpPolicy",
        make_parallel_env("simple_spread_v3", dict(N=3, max_cycles=25)),
        learning_starts=args.learning_starts,
        seed=args.seed,
    )
    model.learn(total_timesteps=args.total_timesteps)

    env = make_parallel_env("simple_spread_v3", dict(N=3, max_cycles=25))
    for episode in range(args.episodes):
        observations, infos = env.reset(seed=args.seed + episode)
        team_return = 0.0
        while env.agents:
            actions, _ = model.predict(observations, deterministic=True)  # {agent: int}
            observations, rewards, terminations, truncations, infos = env.step(actions)
            team_return += sum(rewards.values())
        print(f"episode {episode}: actions for {sorted(actions)}; team return {team_return:.2f}")
    env.close()


if __name__ == "__main__":
    main()
