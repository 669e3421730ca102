# The recipe arms that use the demonstration share and protection, re-measured after demonstrations
# became demonstrations by provenance (issue 19: a slot is one when the expert chose at least half of
# its steps; before, any slot with one expert step counted, so under a 20% gate nearly every slot did),
# with the warm-up arm without share and protection as the ablation. Base and budget as round 1.
#   sb3-qmix benchmark examples/configs/demonstrations_suite.yaml --workers 2
#   python benchmarks/paired.py runs/demonstrations_suite --baseline plain --pairs warmup_dqfd:warmup_margin
description: demonstrations by provenance - the DQfD arms of the recipe sweep, re-measured
seeds: 2
experiments:
  - name: plain
    config: recipe_base.yaml
  # round 1's gate20_dqfd: a random warm-up (the callback's default warm-up is now the expert's, so
  # without warmup_expert_fraction: 0 this arm is warmup_dqfd itself, which its first run showed:
  # the same returns to the digit)
  - name: gate20_dqfd
    config: recipe_base.yaml
    overrides:
      expert: {planner: astar, target_query_rate: 0.2, max_query_fraction: 0.25,
               margin_loss_weight: 1.0, expert_batch_share: 0.25, protected_fraction: 0.25,
               warmup_expert_fraction: 0.0}
  - name: warmup_dqfd
    config: recipe_base.yaml
    overrides:
      expert: {planner: astar, target_query_rate: 0.2, max_query_fraction: 0.25,
               margin_loss_weight: 1.0, expert_batch_share: 0.25, protected_fraction: 0.25,
               warmup_steps: 10_000, warmup_expert_fraction: 1.0}
  # the same without a reserved share of the minibatch and without protected slots
  - name: warmup_margin
    config: recipe_base.yaml
    overrides:
      expert: {planner: astar, target_query_rate: 0.2, max_query_fraction: 0.25,
               margin_loss_weight: 1.0, expert_batch_share: null, protected_fraction: 0.0,
               warmup_steps: 10_000, warmup_expert_fraction: 1.0}
