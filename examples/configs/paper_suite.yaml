# The paper's experiments 1-5 (exp1 in both agent variants), 5 seeds each:
#   sb3-qmix benchmark examples/configs/paper_suite.yaml --workers 2
#   sb3-qmix plot runs/paper_suite
# Experiment 4 needs the llm extra; experiment 5 also needs the fine-tuned adapter (see its
# config). Leave them out with --experiments exp1_qmix_gru exp1_qmix_lstm exp2_qmix_attn exp3_qmix_astar.
description: QMIX on simple_spread N=3 - recurrent, attention, + A* expert, + LLM expert, + fine-tuned LLM expert
seeds: 5
experiments:
  - config: exp1_qmix_gru.yaml
  - config: exp1_qmix_lstm.yaml
  - config: exp2_qmix_attn.yaml
  - config: exp3_qmix_astar.yaml
  - config: exp4_qmix_llm.yaml
  - config: exp5_qmix_llm_finetuned.yaml
  # control: the same expert budget given to a uniformly random planner
  - config: control_random_expert.yaml
