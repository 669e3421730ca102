# Ablation (the paper's future work: "different number of agents"): experiment 3 on simple_spread
# with N=8 agents and landmarks.
base: exp3_qmix_astar.yaml
description: exp3 on simple_spread N=8
env_kwargs: {N: 8}
