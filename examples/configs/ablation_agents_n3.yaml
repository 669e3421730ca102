# Ablation (the paper's future work: "different number of agents"): ablation_base.yaml (experiment 3, query rate 0.1) on simple_spread
# with N=3 agents and landmarks.
base: ablation_base.yaml
description: ablation_base on simple_spread N=3
env_kwargs: {N: 3}
