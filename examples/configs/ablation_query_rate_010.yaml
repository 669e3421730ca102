# Ablation: experiment 3 with an adaptive threshold aiming at 0.1 of the env steps for the expert.
base: exp3_qmix_astar.yaml
description: exp3 with target_query_rate 0.1
expert: {target_query_rate: 0.1}
