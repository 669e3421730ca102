# Control for experiments 3-5: the same expert budget (0.3% of the env steps, chosen where the
# ensemble is most uncertain) handed to a planner that picks uniformly random available actions.
# Whatever exp3-5 gain over exp2 and this control gains too comes from perturbing the data, not
# from the expert's knowledge.
base: exp3_qmix_astar.yaml
description: exp3's uncertainty-gated expert budget with a uniformly random planner
expert:
  planner: random
  planner_kwargs: {}
