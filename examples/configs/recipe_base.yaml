# Base of the expert-recipe sweep (examples/configs/recipe_round1_suite.yaml): MlpPolicy at QMIX's
# defaults (VecSimpleSpread x 8, N=3) with a mixer ensemble of 5 and no expert, 100k env steps.
# MlpPolicy trains ~5x faster than AttnPolicy, which makes the sweep affordable on 2 cores; the
# winning recipe is then measured on AttnPolicy (examples/configs/expert_suite.yaml).
description: QMIX MlpPolicy, defaults, ensemble 5, no expert (recipe sweep base)
env: simple_spread_v3
env_kwargs: {N: 3}
policy: MlpPolicy
total_timesteps: 100_000
algorithm: {ensemble_size: 5}
eval: {freq: 10_000, episodes: 20, final_episodes: 100, seed: 10_000}
