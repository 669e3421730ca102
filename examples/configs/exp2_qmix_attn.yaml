# Experiment 2: QMIX with an attention layer replacing the RNN (AttnPolicy: self-attention over
# the entities of each agent's observation). The base of the expert experiments 3-5.
description: QMIX, attention agent (AttnPolicy), simple_spread N=3
env: simple_spread_v3
env_kwargs: {N: 3}
policy: AttnPolicy
policy_kwargs: {embed_dim: 32, n_heads: 4, n_layers: 1}
# The fast preset's shape on VecSimpleSpread (docs/results.md, benchmarks/train_speed.py): 64
# worlds, one 32-episode update per 8 collected episodes. The preset's decayed learning rate and
# target interval came later: the suites in docs/results.md ran with QMIX's defaults for them.
n_envs: 64
total_timesteps: 300_000
algorithm: {train_freq: [25, step], gradient_steps: 8, learning_starts: 10_000}
eval: {freq: 25_000, episodes: 20, final_episodes: 100, seed: 10_000}
checkpoint: {freq: 100_000, replay_buffer: true}
