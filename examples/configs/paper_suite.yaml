# The paper's experiments 1-5 (exp1 in both agent variants), 5 seeds each:
#   sb3-qmix benchmark examples/configs/paper_suite.yaml --workers 2
#   sb3-qmix plot runs/paper_suite
# Experiment 4 needs the llm extra; experiment 5 also needs the fine-tuned adapter. Leave them out
# with --experiments exp1_qmix_gru exp1_qmix_lstm exp2_qmix_attn exp3_qmix_astar.
# As the paper ran them, the LLM picks the agents' moves (mode: actions), the mode of the table in
# docs/results.md ("The paper's five experiments"); exp4/exp5's own configs allocate (the LLM
# decides which agent serves which landmark, A* moves), the better expert (llm_expert_suite.yaml).
# Experiment 5's action-mode adapter (2,000 A* states, 1 epoch; about 25 minutes on one core):
#   python benchmarks/finetune_quality.py --threads 1 --n-samples 2000 --n-heldout 300 --episodes 20 \
#       --epochs 1 --lr 1e-3 --lora-r 16 --batch-size 8 --output-dir runs/finetune_actions
description: QMIX on simple_spread N=3 - recurrent, attention, + A* expert, + LLM expert, + fine-tuned LLM expert
seeds: 5
experiments:
  - config: exp1_qmix_gru.yaml
  - config: exp1_qmix_lstm.yaml
  - config: exp2_qmix_attn.yaml
  - config: exp3_qmix_astar.yaml
  - config: exp4_qmix_llm.yaml
    overrides: {expert: {planner_kwargs: {mode: actions}}}
  - config: exp5_qmix_llm_finetuned.yaml
    overrides: {expert: {planner_kwargs: {mode: actions, adapter: runs/finetune_actions/gemma-lora}}}
  # control: the same expert budget given to a uniformly random planner
  - config: control_random_expert.yaml
