# Ablation (the paper's future work: "tune the number of ensemble agents"): ablation_base.yaml (experiment 3, query rate 0.1) with a
# mixer ensemble of 3.
base: ablation_base.yaml
description: ablation_base with ensemble_size 3
algorithm: {ensemble_size: 3}
