# The paper's experiments 4 and 5 at the expert recipe: QMIX("AttnPolicy", ensemble_size=5) at the
# defaults (expert_base.yaml, 200k steps), with the LLM as the expert in allocation mode (the LLM
# decides which agent serves which landmark, A* moves them), paired by seed with the arms of
# expert_suite.yaml (plain QMIX, A*, the random-planner control) at the same callback settings and
# so the same expert budget. An allocation is kept for the rest of the episode (allocate_every 25:
# simple_spread episodes are 25 steps; measured in benchmarks/allocation_return.py, keeping it
# costs the optimal allocation 0.2 points and saves 25x the queries).
# Make the fine-tuned adapter first (relative paths are from the directory you run sb3-qmix in):
#   sb3-qmix collect --mode allocate -o runs/finetune/allocations.jsonl --n-samples 2000
#   sb3-qmix finetune runs/finetune/allocations.jsonl -o runs/finetune/gemma-lora-allocate --epochs 2 \
#       --learning-rate 1e-3 --batch-size 8 --lora-layers 9 --dtype bfloat16 --threads 1
# The LLM arms run on the torch backend, the faster one in CPU time on both CPUs measured
# (docs/guide/llm.md: 433 ms against llama.cpp's 619 ms at N=3 on AVX2; bfloat16 on AMX), and the
# one seeds 0-2 ran on. Then
#   sb3-qmix benchmark examples/configs/llm_expert_suite.yaml --workers 2
#   python benchmarks/paired.py runs/llm_expert_suite --baseline plain \
#       --pairs llm_finetuned:random_control llm_finetuned:llm llm:astar llm_finetuned:astar
description: experiments 4 and 5 at the expert recipe (LLM allocates, A* moves), with expert_suite's three arms
seeds: 5
experiments:
  - name: plain
    config: expert_base.yaml
  - name: astar
    config: expert_base.yaml
    overrides: {expert: {planner: astar}}
  - name: random_control
    config: expert_base.yaml
    overrides: {expert: {planner: random}}
  - name: llm
    config: expert_base.yaml
    overrides:
      expert:
        planner: llm
        planner_kwargs: {mode: allocate, decoding: joint, allocate_every: 25, progress: false, backend: torch}
  - name: llm_finetuned
    config: expert_base.yaml
    overrides:
      expert:
        planner: llm
        planner_kwargs: {mode: allocate, decoding: joint, allocate_every: 25, progress: false,
                         backend: torch, adapter: runs/finetune/gemma-lora-allocate}
