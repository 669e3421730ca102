# Experiment 1: QMIX with a recurrent agent network, the QMIX paper's GRU.
#   sb3-qmix train examples/configs/exp1_qmix_gru.yaml --progress
# Algorithm hyperparameters are QMIX's defaults (EPyMARL's QMIX with the changes measured in
# benchmarks/spread.py); budgets here are modest, raise total_timesteps for the final runs.
description: QMIX, GRU agent (RnnPolicy), simple_spread N=3
env: simple_spread_v3
env_kwargs: {N: 3}
policy: RnnPolicy
policy_kwargs: {rnn_type: gru, hidden_dim: 64}
total_timesteps: 100_000
algorithm: {}
eval: {freq: 5_000, episodes: 20, final_episodes: 100, seed: 10_000}
checkpoint: {freq: 20_000, replay_buffer: true}
