# Control for lbf_qmix_expert: the same recipe and budget handed to a uniformly random planner.
base: lbf_qmix_expert.yaml
name: lbf_control_random
description: lbf_qmix_expert's expert budget with a uniformly random planner
expert:
  planner: random
  planner_kwargs: {}
