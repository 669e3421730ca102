# lbf_qmix_expert with a head ensemble (ensemble_type: heads) instead of the mixer ensemble: the
# learner whose head-ensemble std benchmarks/gate_quality.py --task lbf scores (issue 20, part 2).
base: ../../examples/configs/lbf_qmix_expert.yaml
name: lbf_qmix_expert_heads
description: lbf_qmix_expert with 5 bootstrapped Q heads (ensemble_type heads) as the gate's ensemble
algorithm: {gamma: 0.9, ensemble_size: 5, ensemble_type: heads}
