# Experiment 5: as experiment 4 with the LLM LoRA-fine-tuned on A* rollouts. Make the adapter first
# (relative paths are from the directory you run sb3-qmix in):
#   sb3-qmix collect -o runs/finetune/expert.jsonl --n-samples 1000
#   sb3-qmix finetune runs/finetune/expert.jsonl -o runs/finetune/gemma-lora
base: exp4_qmix_llm.yaml
description: QMIX + AttnPolicy + LLM expert fine-tuned on A* rollouts (LoRA)
expert:
  planner_kwargs: {adapter: runs/finetune/gemma-lora}
