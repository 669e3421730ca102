# Issue 20, part 4: does the gate aim? LBF 8x8-2p-2f-coop, 200k env steps, 5 seeds, paired by seed.
# Every expert arm has the same expert (LbfPlanner), recipe (10k-step expert warm-up, DQfD margin, a
# quarter of each minibatch from demonstrations) and 5-mixer ensemble, on 8 envs (acting batched:
# a third of the CPU time of one env; lbforaging itself, vectorized: false); only the gate differs:
#   lbf_qmix             plain QMIX, no expert
#   lbf_qmix_expert      the callback's default gate (ensemble std) at 20% of steps
#   lbf_gate05_std       the same gate at 5% (target_query_rate and budget 0.05)
#   lbf_gate05_gap       the action-gap gate at 5%
#   lbf_gate05_random    the same budget on steps drawn uniformly at random (the control)
#   sb3-qmix benchmark examples/configs/lbf_query_efficiency_suite.yaml --workers 2
#   python benchmarks/paired.py runs/lbf_query_efficiency_suite --baseline lbf_qmix \
#       --pairs lbf_gate05_std:lbf_gate05_random lbf_gate05_gap:lbf_gate05_random \
#       --gain-share lbf_gate05_std:lbf_qmix_expert lbf_gate05_gap:lbf_qmix_expert
description: the gate at 20% and 5% of steps against a random 5% on LBF 8x8-2p-2f-coop
seeds: 5
overrides: {total_timesteps: 200_000, n_envs: 8, vectorized: false}
experiments:
  - config: lbf_qmix.yaml
  - config: lbf_qmix_expert.yaml
  - name: lbf_gate05_std
    config: lbf_qmix_expert.yaml
    overrides: {expert: {target_query_rate: 0.05, max_query_fraction: 0.05}}
  - name: lbf_gate05_gap
    config: lbf_qmix_expert.yaml
    overrides: {expert: {gate_signal: action_gap, target_query_rate: 0.05, max_query_fraction: 0.05}}
  - name: lbf_gate05_random
    config: lbf_qmix_expert.yaml
    overrides: {expert: {gate_signal: random, target_query_rate: 0.05, max_query_fraction: 0.05}}
