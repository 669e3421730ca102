# Multi-robot warehouse, rware-tiny-2ag-v2 (pip install "sb3_qmix[rware]"): two robots fetch
# requested shelves, deliver them (reward 1) and put them back; 500-step episodes. A delivery
# takes 15-25 steps, so gamma 0.99 (at 0.9 a delivery is worth almost nothing from the shelf).
# Trained on VecRware (the batched port of rware, 16 warehouses), evaluated on rware itself.
# Long episodes: QMIX learns from 100-step windows (its default sequence_length for episodes
# longer than 100) and makes one 32-window update per window collected, 10,000 updates per 1M
# env steps; the target network is copied every 200 updates (EPyMARL's interval). Target budget
# 1M env steps:
#   python benchmarks/real_envs.py --task rware --seeds 3 --total-timesteps 1000000
name: rware_qmix
description: plain QMIX (MlpPolicy, gamma 0.99) on RWARE tiny 2ag
env: rware:rware-tiny-2ag-v2
env_kwargs: {}
n_envs: 16
policy: MlpPolicy
total_timesteps: 1_000_000
seed: 0
algorithm: {gamma: 0.99, buffer_size: 250_000, target_update_interval: 20_000}
eval:
  freq: 50_000
  episodes: 5
  final_episodes: 20
  seed: 10_000
