# Second round of the expert-recipe sweep (see recipe_round1_suite.yaml): the expert warm-up + DQfD arm,
# the best of round one, with DAgger-style advice (the expert labels the learner's own steps),
# a longer warm-up and a stronger margin, and the random-planner control of the leading arm.
#   sb3-qmix benchmark examples/configs/recipe_round2_suite.yaml --workers 2
description: expert recipe sweep, round 2 - advice, warm-up length, margin weight, control
seeds: 2
experiments:
  - name: warmup_dqfd_advice50
    config: recipe_base.yaml
    overrides:
      expert: {planner: astar, target_query_rate: 0.2, max_query_fraction: 0.25,
               margin_loss_weight: 1.0, expert_batch_share: 0.25, protected_fraction: 0.25,
               warmup_steps: 10_000, warmup_expert_fraction: 1.0, advice_fraction: 0.5}
  - name: warmup_dqfd_advice100
    config: recipe_base.yaml
    overrides:
      expert: {planner: astar, target_query_rate: 0.2, max_query_fraction: 0.25,
               margin_loss_weight: 1.0, expert_batch_share: 0.25, protected_fraction: 0.25,
               warmup_steps: 10_000, warmup_expert_fraction: 1.0, advice_fraction: 1.0}
  - name: warmup20k_dqfd
    config: recipe_base.yaml
    overrides:
      expert: {planner: astar, target_query_rate: 0.2, max_query_fraction: 0.25,
               margin_loss_weight: 1.0, expert_batch_share: 0.25, protected_fraction: 0.25,
               warmup_steps: 20_000, warmup_expert_fraction: 1.0}
  - name: warmup_dqfd_margin3
    config: recipe_base.yaml
    overrides:
      expert: {planner: astar, target_query_rate: 0.2, max_query_fraction: 0.25,
               margin_loss_weight: 3.0, expert_batch_share: 0.25, protected_fraction: 0.25,
               warmup_steps: 10_000, warmup_expert_fraction: 1.0}
  - name: warmup_dqfd_advice100_random
    config: recipe_base.yaml
    overrides:
      expert: {planner: random, target_query_rate: 0.2, max_query_fraction: 0.25,
               margin_loss_weight: 1.0, expert_batch_share: 0.25, protected_fraction: 0.25,
               warmup_steps: 10_000, warmup_expert_fraction: 1.0, advice_fraction: 1.0}
