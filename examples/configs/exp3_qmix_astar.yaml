# Experiment 3: QMIX + attention + an A* expert. A mixer ensemble of 5 measures the uncertainty;
# where it is high (adaptive threshold: about 10% of the env steps), AStarPlanner chooses the
# joint action. AStarPlanner is multi-agent (Hungarian assignment + prioritised space-time A*);
# the paper's A* planned each agent alone: see ablation_astar_single.yaml.
base: exp2_qmix_attn.yaml
description: QMIX + AttnPolicy + multi-agent A* expert (ensemble 5, target query rate 0.1)
algorithm: {ensemble_size: 5}
expert:
  planner: astar
  planner_kwargs: {}
  uncertainty_threshold: adaptive
  target_query_rate: 0.1
  max_query_fraction: 0.25
