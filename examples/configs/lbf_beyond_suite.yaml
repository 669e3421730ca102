# Issue 20, part 5: foraging beyond the benchmark, 8 envs (VecLbf; one update per stored episode, as
# with one env), the callback's default recipe with LbfPlanner:
#   lbf8_qmix_expert_500k   8x8-2p-2f-coop, 500k steps (EPyMARL's QMIX reaches 0.96 at 2M)
#   lbf8_qmix_expert_500k_gs2  the same with two gradient steps per stored episode (an ablation:
#                           the default's one update per episode is the suspected bound)
#   lbf8_qmix_expert_500k_rnn  the same with GRU agents (RnnPolicy): the feed-forward agents' greedy
#                           policy loops in 7-8% of the episodes (0.92 greedy, 0.98 with 5% random
#                           actions: benchmarks/eval_epsilon.py), as on RWARE, where memory fixed it
#                           measured: 0.975 / 0.990 / 0.980 over seeds 0-2 (docs/results.md)
#   lbf8_qmix_expert_200k(_ties)  8x8 at 200k, the recipe without and with label_ties (a first look
#                           at ties on the task the defaults were chosen on)
#   lbf8_qmix_expert_200k_stall5  the 200k recipe with the stall rescue (stall_steps 5): MLP agents'
#                           greedy loops (the same joint action into a wall) are stalls;
#                           measured: 0.897 over 3 seeds against the recipe's 0.802 (+0.095 ± 0.102)
#   lbf8_qmix_expert_200k_q245  the stall arm's control: the recipe with the gate's rate raised from
#                           20% to 24.5% of the steps, so that it makes about as many expert calls as
#                           the stall arm (56,124 against 47,927): is the rescue's gain the extra data?
#                           measured: 0.830 over 3 seeds; the rescue minus this control +0.067 ± 0.100
#   lbf15_qmix              plain QMIX on 15x15, 4 players, 5 foods, 1M steps
#   lbf15_qmix_expert       the same with the expert
#   lbf15_qmix_expert_rnn_pilot  GRU agents, 300k steps: does memory help here too? (a look, one seed)
#   lbf15_qmix_rnn          plain QMIX with GRU agents (EPyMARL's QMIX is recurrent), 1M steps
#   lbf15_qmix_expert_rnn_ties  GRU agents + the expert, its margin over the set of equally good
#                           moves (label_ties: the planner's ties, not the one its tie-break picked)
#   lbf15_qmix_expert_rnn_ties_gs2_500k  the same with two updates per stored episode, 500k steps
#                           (an ablation: does learning speed bound the ties arm's steady climb?)
#   lbf15_qmix_expert_rnn_ties_advice_500k  the ties arm with the expert's advice on a quarter of the
#                           learner's own steps (DAgger-style labels, advice_fraction 0.25), 500k steps:
#                           do labels on the learner's states undo its deadlocks (agents loading beside
#                           items they cannot lift alone, waiting for partners that never come)?
#   lbf15_qmix_expert_rnn_ties_stall5  the ties arm with the stall rescue (stall_steps 5): where the
#                           agents' own steps left the state unchanged 5 times in a row, the expert
#                           plays the next 5 steps, so its labels reach the deadlocks the greedy
#                           learner ends in (55 of 100 greedy episodes of the ties arm, seed 0);
#                           measured, seed 0: 0.238 (ties arm 0.248), 58 of 100 stuck
#   lbf15_qmix_expert_rnn_ties_g99_500k  the ties arm with EPyMARL's discount (gamma 0.99 instead of the
#                           LBF configs' 0.9), 500k steps: on 15x15 an item can be 20 or more steps away,
#                           and 0.9^20 = 0.12 makes loading beside the nearest item look better than
#                           walking to the group's (the deadlocks); measured, seed 0: 0.030
#   lbf15_qmix_expert_rnn_ties_js_500k  the ties arm with JSRL's jump start (the expert plays the first
#                           h ~ U{0..h_max} steps of each episode, h_max falling from 25 to 0 over 75% of
#                           training), 500k steps: a curriculum from the end, JSRL's case of sparse
#                           long-horizon tasks (on simple_spread, dense, it added nothing);
#                           measured, seed 0: 0.254 at 500k, 66 of 100 stuck
#   lbf15_qmix_expert_rnn128_ties_500k  the ties arm with 128-unit GRU agents, 500k steps (an ablation:
#                           does capacity bound it? cloning the expert at 256 units fits 84% against 77%)
#                           measured, seed 0: 0.199 at 500k (and 0.184 with gradient_steps 2)
#   lbf15_qmix_expert_rnn_ties_imit_500k  the ties arm leaning on imitation, 500k steps: half of each
#                           minibatch from demonstrations and the margin loss at weight 3 (a clone
#                           trained on 160k expert steps plays 0.326, above the arm's 0.236 at 1M)
#                           measured, seed 0: 0.266 at 500k, 60 of 100 stuck
# lbforaging 2.0 registers 15x15-4p with at most 4 foods: EPyMARL's Foraging-15x15-4p-5f is
# Foraging-15x15-4p-4f-v3 with max_num_food 5.
#   sb3-qmix benchmark examples/configs/lbf_beyond_suite.yaml --workers 2
description: LBF beyond the benchmark (issue 20, part 5)
seeds: 3
overrides: {n_envs: 8}
experiments:
  - name: lbf8_qmix_expert_500k
    config: lbf_qmix_expert.yaml
    overrides: {total_timesteps: 500_000}
  - name: lbf8_qmix_expert_500k_gs2
    config: lbf_qmix_expert.yaml
    overrides: {total_timesteps: 500_000, algorithm: {gradient_steps: 2}}
  - name: lbf8_qmix_expert_500k_rnn
    config: lbf_qmix_expert.yaml
    overrides: {total_timesteps: 500_000, policy: RnnPolicy}
  - name: lbf8_qmix_expert_200k
    config: lbf_qmix_expert.yaml
    overrides: {total_timesteps: 200_000}
  - name: lbf8_qmix_expert_200k_ties
    config: lbf_qmix_expert.yaml
    overrides: {total_timesteps: 200_000, expert: {label_ties: true}}
  - name: lbf15_qmix
    config: lbf_qmix.yaml
    overrides: {env: "lbforaging:Foraging-15x15-4p-4f-v3", env_kwargs: {max_num_food: 5}, total_timesteps: 1_000_000}
  - name: lbf15_qmix_rnn
    config: lbf_qmix.yaml
    overrides: {env: "lbforaging:Foraging-15x15-4p-4f-v3", env_kwargs: {max_num_food: 5}, total_timesteps: 1_000_000,
                policy: RnnPolicy}
  - name: lbf15_qmix_expert_rnn_pilot
    config: lbf_qmix_expert.yaml
    overrides: {env: "lbforaging:Foraging-15x15-4p-4f-v3", env_kwargs: {max_num_food: 5}, total_timesteps: 300_000,
                policy: RnnPolicy}
  - name: lbf15_qmix_expert
    config: lbf_qmix_expert.yaml
    overrides: {env: "lbforaging:Foraging-15x15-4p-4f-v3", env_kwargs: {max_num_food: 5}, total_timesteps: 1_000_000}
  - name: lbf15_qmix_expert_rnn_ties
    config: lbf_qmix_expert.yaml
    overrides: {env: "lbforaging:Foraging-15x15-4p-4f-v3", env_kwargs: {max_num_food: 5}, total_timesteps: 1_000_000,
                policy: RnnPolicy, expert: {label_ties: true}}
  - name: lbf15_qmix_expert_rnn_ties_gs2_500k
    config: lbf_qmix_expert.yaml
    overrides: {env: "lbforaging:Foraging-15x15-4p-4f-v3", env_kwargs: {max_num_food: 5}, total_timesteps: 500_000,
                policy: RnnPolicy, expert: {label_ties: true}, algorithm: {gradient_steps: 2}}
  - name: lbf15_qmix_expert_rnn128_ties_500k
    config: lbf_qmix_expert.yaml
    overrides: {env: "lbforaging:Foraging-15x15-4p-4f-v3", env_kwargs: {max_num_food: 5}, total_timesteps: 500_000,
                policy: RnnPolicy, policy_kwargs: {hidden_dim: 128}, expert: {label_ties: true}}
  - name: lbf15_qmix_expert_rnn_ties_advice_500k
    config: lbf_qmix_expert.yaml
    overrides: {env: "lbforaging:Foraging-15x15-4p-4f-v3", env_kwargs: {max_num_food: 5}, total_timesteps: 500_000,
                policy: RnnPolicy, expert: {label_ties: true, advice_fraction: 0.25}}
  - name: lbf15_qmix_expert_rnn_ties_stall5
    config: lbf_qmix_expert.yaml
    overrides: {env: "lbforaging:Foraging-15x15-4p-4f-v3", env_kwargs: {max_num_food: 5}, total_timesteps: 1_000_000,
                policy: RnnPolicy, expert: {label_ties: true, stall_steps: 5}}
  - name: lbf15_qmix_expert_rnn_ties_js_500k
    config: lbf_qmix_expert.yaml
    overrides: {env: "lbforaging:Foraging-15x15-4p-4f-v3", env_kwargs: {max_num_food: 5}, total_timesteps: 500_000,
                policy: RnnPolicy, expert: {label_ties: true, jump_start_steps: 25, jump_start_fraction: 0.75}}
  - name: lbf15_qmix_expert_rnn_ties_g99_500k
    config: lbf_qmix_expert.yaml
    overrides: {env: "lbforaging:Foraging-15x15-4p-4f-v3", env_kwargs: {max_num_food: 5}, total_timesteps: 500_000,
                policy: RnnPolicy, algorithm: {gamma: 0.99}, expert: {label_ties: true}}
  - name: lbf8_qmix_expert_200k_stall5
    config: lbf_qmix_expert.yaml
    overrides: {total_timesteps: 200_000, expert: {stall_steps: 5}}
  - name: lbf8_qmix_expert_200k_q245
    config: lbf_qmix_expert.yaml
    overrides: {total_timesteps: 200_000, expert: {target_query_rate: 0.245}}
  - name: lbf15_qmix_expert_rnn_ties_imit_500k
    config: lbf_qmix_expert.yaml
    overrides: {env: "lbforaging:Foraging-15x15-4p-4f-v3", env_kwargs: {max_num_food: 5}, total_timesteps: 500_000,
                policy: RnnPolicy, expert: {label_ties: true, expert_batch_share: 0.5, margin_loss_weight: 3.0}}
