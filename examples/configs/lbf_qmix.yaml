# Level-based foraging, Foraging-8x8-2p-2f-coop-v3 (pip install "sb3_qmix[lbf]"): two agents must
# load each food item together. Plain QMIX at the package's defaults (gamma 0.9; at EPyMARL's 0.99
# plain QMIX scored 0.015 after 200k steps, issue 13). The target budget is EPyMARL's 2M env steps:
#   sb3-qmix benchmark examples/configs/real_envs_suite.yaml --experiments lbf_qmix lbf_qmix_expert lbf_control_random
# or, at a small budget, python benchmarks/real_envs.py --task lbf (see docs/results.md).
name: lbf_qmix
description: plain QMIX (MlpPolicy, defaults, gamma 0.9) on LBF 8x8-2p-2f-coop
env: lbforaging:Foraging-8x8-2p-2f-coop-v3
env_kwargs: {}
# One field, as in the documented results: the batched port VecLbf (the default for the name)
# replays the original env's episodes at any n_envs, so n_envs: 1 keeps those runs as they were.
n_envs: 1
policy: MlpPolicy
total_timesteps: 2_000_000
seed: 0
algorithm: {gamma: 0.9}
eval:
  freq: 20_000
  episodes: 20
  final_episodes: 100
  seed: 10_000
