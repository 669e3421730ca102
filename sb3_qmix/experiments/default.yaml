# The built-in config of `sb3-qmix train` (no CONFIG given): AttnPolicy on simple_spread N=3,
# QMIX's defaults, 200k env steps. A CONFIG.yaml given to `sb3-qmix train` replaces it; flags
# (--seed, --total-timesteps, --policy, --env, --n-agents, --set KEY=VALUE) override either.
name: qmix
env: simple_spread_v3
env_kwargs: {N: 3}
policy: AttnPolicy
total_timesteps: 200_000
seed: 0
algorithm: {}
eval:
  freq: 10_000        # evaluation curve (eval.csv in --log-dir): every 10k env steps, 20 episodes
  episodes: 20
  final_episodes: 100 # the final table (--eval-episodes)
  seed: 10_000
