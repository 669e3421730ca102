# Multi-robot warehouse, rware-tiny-2ag-v2 (pip install "sb3_qmix[rware]"): two robots fetch
# requested shelves, deliver them (reward 1) and put them back; 500-step episodes. A delivery
# takes 15-25 steps, so gamma 0.99 (at 0.9 a delivery is worth almost nothing from the shelf).
# Plain QMIX scored 0.00 after 50k steps (issue 13). Target budget 1M env steps:
#   sb3-qmix benchmark examples/configs/real_envs_suite.yaml --experiments rware_qmix rware_qmix_expert rware_control_random
name: rware_qmix
description: plain QMIX (MlpPolicy, gamma 0.99) on RWARE tiny 2ag
env: rware:rware-tiny-2ag-v2
env_kwargs: {}
policy: MlpPolicy
total_timesteps: 1_000_000
seed: 0
algorithm: {gamma: 0.99}
eval:
  freq: 50_000
  episodes: 5
  final_episodes: 20
  seed: 10_000
