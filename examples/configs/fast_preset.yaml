# The fast preset (examples/fast_preset.py; docs/results.md, "The fast preset"): MlpPolicy on 64
# VecSimpleSpread worlds, one 32-episode update per 8 collected episodes, the learning rate
# decayed linearly from 2e-3 to 2e-5 over the run, a hard target copy every 16,000 env steps
# (80 updates) and a final epsilon of 0.02. Measured (seed 0, 2026-12-15): 5M steps in 6.5
# minutes with the evaluations, then -24.7 +/- 9.1 over 100 mpe2 episodes, the same model as
# `python benchmarks/train_speed.py --seed 0` (docs/results.md, "The fast preset").
#   sb3-qmix train examples/configs/fast_preset.yaml
description: QMIX fast preset, MlpPolicy, simple_spread N=3
env: simple_spread_v3
env_kwargs: {N: 3}
policy: MlpPolicy
n_envs: 64
total_timesteps: 5_000_000
algorithm:
  train_freq: [25, step]
  gradient_steps: 8
  learning_starts: 10_000
  learning_rate: {start: 2.0e-3, end: 2.0e-5}
  target_update_interval: 16_000
  exploration_final_eps: 0.02
eval: {freq: 250_000, episodes: 20, final_episodes: 100, seed: 10_000}
checkpoint: {freq: 1_000_000, replay_buffer: false}
