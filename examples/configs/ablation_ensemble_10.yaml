# Ablation (the paper's future work: "tune the number of ensemble agents"): experiment 3 with a
# mixer ensemble of 10.
base: exp3_qmix_astar.yaml
description: exp3 with ensemble_size 10
algorithm: {ensemble_size: 10}
