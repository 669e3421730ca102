# Experiment 3: QMIX + attention + an A* expert. A mixer ensemble of 5 measures the uncertainty;
# where it is high (adaptive threshold: about 0.3% of the env steps), AStarPlanner chooses the
# joint action. AStarPlanner is multi-agent (Hungarian assignment + prioritised space-time A*);
# the paper's A* planned each agent alone: see ablation_astar_single.yaml.
base: exp2_qmix_attn.yaml
description: QMIX + AttnPolicy + multi-agent A* expert (ensemble 5, target query rate 0.003)
algorithm: {ensemble_size: 5}
expert:
  planner: astar
  planner_kwargs: {}
  uncertainty_threshold: adaptive
  # 0.3% of the env steps (about 900 of 300k): what the LLM expert can afford on 2 CPU cores
  # (~0.2 s per query); A* gets the same budget so the two experts compare at equal queries.
  target_query_rate: 0.003
  max_query_fraction: 0.005
  # The paper's mechanism only, as these experiments were run (docs/results.md): no expert warm-up,
  # no margin loss, no demonstration share. The callback's defaults (the measured recipe) turn them
  # on; examples/configs/expert_suite.yaml measures that recipe.
  warmup_expert_fraction: 0.0
  margin_loss_weight: null
  expert_batch_share: null
  protected_fraction: 0.0
