# rware_qmix + the RWARE grid expert (sb3_qmix.planners.RwarePlanner: Hungarian shelf allocation,
# space-time A* under RWARE's moves) through ExpertExplorationCallback at its defaults: the
# recipe of docs/guide/expert.md (an expert-played warm-up, the DQfD margin, a quarter of each
# minibatch's transitions from demonstrations, the uncertainty gate at 20% of steps).
base: rware_qmix.yaml
name: rware_qmix_expert
description: rware_qmix with the RWARE expert, the callback's default recipe (5-mixer ensemble)
algorithm: {gamma: 0.99, buffer_size: 250_000, target_update_interval: 20_000, ensemble_size: 5}
expert:
  planner: rware
