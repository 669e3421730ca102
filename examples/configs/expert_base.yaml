# Base of the expert suite (examples/configs/expert_suite.yaml): what the README's users run,
# QMIX("AttnPolicy", "simple_spread_v3", ensemble_size=5) at QMIX's defaults (VecSimpleSpread x 8,
# N=3), 200k env steps, no expert. The ensemble trains beside the learner without changing it.
description: QMIX AttnPolicy, defaults, ensemble 5, no expert
env: simple_spread_v3
env_kwargs: {N: 3}
policy: AttnPolicy
total_timesteps: 200_000
algorithm: {ensemble_size: 5}
eval: {freq: 10_000, episodes: 20, final_episodes: 100, seed: 10_000}
