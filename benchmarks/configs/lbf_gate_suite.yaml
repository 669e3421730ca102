# The learners benchmarks/gate_quality.py --task lbf scores (issue 20, part 2): the LBF expert arm
# with the mixer ensemble (the default recipe) and with a head ensemble, seed 0:
#   sb3-qmix benchmark benchmarks/configs/lbf_gate_suite.yaml --seeds 1 --total-timesteps 150000 --runs-dir runs/lbf_gate
description: LBF 8x8-2p-2f-coop expert arm, mixer and head ensembles, for the gate-quality benchmark
seeds: 1
experiments:
  - config: ../../examples/configs/lbf_qmix_expert.yaml
  - config: lbf_qmix_expert_heads.yaml
