# sb3-qmix tune examples/configs/tune_qmix_attn.yaml --trials 20: an Optuna study over experiment
# 2's learning rate, batch and attention width, each trial on 100k env steps, pruned on its
# evaluation curve. Then: sb3-qmix train runs/tune/tune_qmix_attn/best.yaml
base: exp2_qmix_attn.yaml
description: Optuna search over experiment 2 (AttnPolicy), 100k steps per trial
total_timesteps: 100_000
eval: {freq: 10_000, episodes: 10, final_episodes: 20, seed: 10_000}
tune:
  search_space:
    algorithm.learning_rate: {low: 1e-4, high: 5e-3, log: true}
    algorithm.batch_size: [16, 32, 64]
    algorithm.td_lambda: {low: 0.0, high: 0.8}
    policy_kwargs.embed_dim: {low: 16, high: 64, step: 16}
  sampler: tpe
  seed: 0
  pruner: median
  n_startup_trials: 5
