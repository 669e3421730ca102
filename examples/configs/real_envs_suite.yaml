# RWARE tiny 2ag and LBF 8x8-2p-2f-coop as they come (issue 13): plain QMIX, QMIX + the task's
# grid expert, and the random-planner control, 3 seeds each, at the target budgets (1M / 2M steps):
#   sb3-qmix benchmark examples/configs/real_envs_suite.yaml --workers 2
#   sb3-qmix plot runs/real_envs_suite
# Needs pip install "sb3_qmix[rware,lbf]". A small-budget run: python benchmarks/real_envs.py.
description: plain QMIX, QMIX + grid expert, random-planner control on RWARE tiny 2ag and LBF 8x8-2p-2f-coop
seeds: 3
experiments:
  - config: lbf_qmix.yaml
  - config: lbf_qmix_expert.yaml
  - config: lbf_control_random.yaml
  - config: rware_qmix.yaml
  - config: rware_qmix_expert.yaml
  - config: rware_control_random.yaml
  # RWARE tiny 4ag (issue 19): the same three arms with four robots
  - name: rware4_qmix
    config: rware_qmix.yaml
    overrides: {env: "rware:rware-tiny-4ag-v2"}
  - name: rware4_qmix_expert
    config: rware_qmix_expert.yaml
    overrides: {env: "rware:rware-tiny-4ag-v2"}
  - name: rware4_control_random
    config: rware_control_random.yaml
    overrides: {env: "rware:rware-tiny-4ag-v2"}
  # RWARE tiny 2ag, issue 19's second round, measured worse: epsilon over the first 100k steps (not
  # 250k) and the learning rate decaying linearly to a tenth gave 11.8 and 9.5 on seeds 0 and 1,
  # against 16.1 and 12.0 at the defaults (docs/results.md, "RWARE learned").
  - name: rware_qmix_expert_v2
    config: rware_qmix_expert.yaml
    overrides:
      algorithm: {exploration_fraction: 0.1, learning_rate: {start: 1.0e-3, end: 1.0e-4}}
  # The same recipe with recurrent agents (GRU, EPyMARL's agent for RWARE): a greedy MLP agent that
  # sees 3x3 cells has no memory and can loop (seed 1 of rware_qmix_expert scores 12.0 greedy, 14.35
  # with 2% random actions); an update costs 2.5x the MLP's. 1M steps: 24.98 over 3 seeds, against
  # 13.90 for rware_qmix_expert (docs/results.md, "Recurrent agents: the target met").
  - name: rware_qmix_expert_rnn
    config: rware_qmix_expert.yaml
    overrides: {policy: RnnPolicy}
  # ... and the arms it is compared with, with the same recurrent agents
  - name: rware_qmix_rnn
    config: rware_qmix.yaml
    overrides: {policy: RnnPolicy}
  - name: rware_control_random_rnn
    config: rware_control_random.yaml
    overrides: {policy: RnnPolicy}
