# Experiment 1: QMIX with a recurrent agent network, the QMIX paper's GRU.
#   sb3-qmix train examples/configs/exp1_qmix_gru.yaml --progress
# Algorithm hyperparameters are QMIX's defaults (EPyMARL's QMIX with the changes measured in
# benchmarks/spread.py) on the fast preset below; 300k env steps is the budget docs/results.md ran.
description: QMIX, GRU agent (RnnPolicy), simple_spread N=3
env: simple_spread_v3
env_kwargs: {N: 3}
policy: RnnPolicy
policy_kwargs: {rnn_type: gru, hidden_dim: 64}
# The fast preset's shape on VecSimpleSpread (docs/results.md, benchmarks/train_speed.py): 64
# worlds, one 32-episode update per 8 collected episodes. The preset's decayed learning rate and
# target interval came later: the suites in docs/results.md ran with QMIX's defaults for them.
n_envs: 64
total_timesteps: 300_000
algorithm: {train_freq: [25, step], gradient_steps: 8, learning_starts: 10_000}
eval: {freq: 25_000, episodes: 20, final_episodes: 100, seed: 10_000}
checkpoint: {freq: 100_000, replay_buffer: true}
