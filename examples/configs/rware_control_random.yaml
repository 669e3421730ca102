# Control for rware_qmix_expert: the same recipe and budget handed to a uniformly random planner.
base: rware_qmix_expert.yaml
name: rware_control_random
description: rware_qmix_expert's expert budget with a uniformly random planner
expert:
  planner: random
  planner_kwargs: {}
