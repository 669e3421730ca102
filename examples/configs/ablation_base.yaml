# The reference point of the ablations: experiment 3 (QMIX + AttnPolicy + multi-agent A*,
# ensemble 5, N=3) with the expert asked at about 10% of the env steps instead of 0.3%, a budget
# A* can afford (about 1 ms per plan) and at which an expert could plausibly change learning.
# ablation_ensemble_5, ablation_query_rate_010, ablation_astar_multi and ablation_agents_n3 are
# this same config under the name of their group.
base: exp3_qmix_astar.yaml
description: ablation_base with the expert at a target query rate of 0.1 (the ablations' reference)
expert:
  target_query_rate: 0.1
  max_query_fraction: 0.25
