# lbf_qmix + the LBF grid expert (sb3_qmix.planners.LbfPlanner: food allocated to groups whose
# levels add up, space-time A*, loading together) through ExpertExplorationCallback. Every
# callback argument is spelled out: the callback's defaults are being reworked.
base: lbf_qmix.yaml
name: lbf_qmix_expert
description: lbf_qmix with the LBF expert acting where the 5-mixer ensemble is most uncertain (~20% of steps)
algorithm: {gamma: 0.9, ensemble_size: 5}
expert:
  planner: lbf
  uncertainty_threshold: adaptive
  target_query_rate: 0.2
  max_query_fraction: 0.3
  warmup_steps: null
  plan_horizon: 1
  expert_margin: 1.0
  expert_margin_gap: 0.8
