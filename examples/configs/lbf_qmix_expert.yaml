# lbf_qmix + the LBF grid expert (sb3_qmix.planners.LbfPlanner: food allocated to groups whose
# levels add up, space-time A*, loading together) through ExpertExplorationCallback at its
# defaults: the recipe of docs/guide/expert.md (an expert-played warm-up, the DQfD margin, a
# quarter of each minibatch from the expert's episodes, the uncertainty gate at 20% of steps).
base: lbf_qmix.yaml
name: lbf_qmix_expert
description: lbf_qmix with the LBF expert, the callback's default recipe (5-mixer ensemble)
algorithm: {gamma: 0.9, ensemble_size: 5}
expert:
  planner: lbf
