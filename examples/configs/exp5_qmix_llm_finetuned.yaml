# Experiment 5: as experiment 4 with the LLM LoRA-fine-tuned on optimal allocations. Make the adapter
# first (relative paths are from the directory you run sb3-qmix in):
#   sb3-qmix collect --mode allocate -o runs/finetune/allocations.jsonl --n-samples 1000
#   sb3-qmix finetune runs/finetune/allocations.jsonl -o runs/finetune/gemma-lora --epochs 2 \
#       --learning-rate 1e-3 --batch-size 8 --lora-layers 9 --dtype bfloat16 --threads 1
base: exp4_qmix_llm.yaml
description: QMIX + AttnPolicy + LLM expert fine-tuned on optimal allocations (LoRA; LLM allocates, A* moves)
expert:
  planner_kwargs: {adapter: runs/finetune/gemma-lora}
