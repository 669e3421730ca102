# rware_qmix + the RWARE grid expert (sb3_qmix.planners.RwarePlanner: Hungarian shelf allocation,
# space-time A* under RWARE's moves) through ExpertExplorationCallback, every argument spelled out.
base: rware_qmix.yaml
name: rware_qmix_expert
description: rware_qmix with the RWARE expert acting where the 5-mixer ensemble is most uncertain (~20% of steps)
algorithm: {gamma: 0.99, ensemble_size: 5}
expert:
  planner: rware
  uncertainty_threshold: adaptive
  target_query_rate: 0.2
  max_query_fraction: 0.3
  warmup_steps: null
  plan_horizon: 1
  expert_margin: 1.0
  expert_margin_gap: 0.8
