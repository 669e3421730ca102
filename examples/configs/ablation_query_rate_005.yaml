# Ablation: ablation_base.yaml (experiment 3) with an adaptive threshold aiming at 0.05 of the env steps for the expert.
base: ablation_base.yaml
description: ablation_base with target_query_rate 0.05
expert: {target_query_rate: 0.05}
