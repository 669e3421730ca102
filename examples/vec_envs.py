"""From a PettingZoo ParallelEnv to the VecEnvs QMIX trains on.

    python examples/vec_envs.py --total-timesteps 20000 --n-envs 8

Shows the adapter's spaces, ``make_ma_vec_env`` with one PettingZoo env per slot (in this process
or in subprocesses) and the batched ``VecSimpleSpread``, then trains QMIX on the latter.
"""

from __future__ import annotations

import argparse
import time

from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

from sb3_qmix import QMIX, ParallelEnvAdapter, make_ma_vec_env
from sb3_qmix.envs import make_parallel_env


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--total-timesteps", type=int, default=20_000)
    parser.add_argument("--learning-starts", type=int, default=1_000)
    parser.add_argument("--n-envs", type=int, default=8)
    parser.add_argument("--subproc", action="store_true", help="also build a SubprocVecEnv of PettingZoo envs")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    # One adapter = one whole team as a gymnasium env.
    adapter = ParallelEnvAdapter(make_parallel_env("simple_spread_v3", dict(N=3, max_cycles=25)))
    print("observation space:", adapter.observation_space)
    print("action space:", adapter.action_space)
    print("episode limit:", adapter.max_episode_length, "entity layout:", adapter.entity_layout)

    # One PettingZoo env per VecEnv slot, each wrapped in SB3's Monitor.
    vec_cls = SubprocVecEnv if args.subproc else DummyVecEnv
    pz_env = make_ma_vec_env(
        "simple_spread_v3", n_envs=2, seed=args.seed, env_kwargs=dict(N=3, max_cycles=25), vec_env_cls=vec_cls
    )
    obs = pz_env.reset()
    print(f"{type(pz_env).__name__}: obs {obs['obs'].shape}, state {obs['state'].shape}, mask {obs['action_mask'].shape}")
    pz_env.close()

    # The same task as one batched numpy VecEnv (same spaces, physics and rewards as mpe2).
    env = make_ma_vec_env("simple_spread_v3", n_envs=args.n_envs, seed=args.seed, vectorized=True)
    model = QMIX("AttnPolicy", env, learning_starts=args.learning_starts, seed=args.seed)
    start = time.perf_counter()
    model.learn(total_timesteps=args.total_timesteps)
    seconds = time.perf_counter() - start
    print(f"trained {model.num_timesteps} env steps on {args.n_envs} VecSimpleSpread worlds in {seconds:.1f} s")


if __name__ == "__main__":
    main()
