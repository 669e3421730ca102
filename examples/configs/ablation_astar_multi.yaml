# Ablation: multi-agent A* (AStarPlanner's defaults: each agent's space-time path is planned
# around the paths reserved by the agents planned before it). Same as ablation_base.yaml.
base: ablation_base.yaml
description: ablation_base with multi-agent (prioritised, reservation-table) A*
expert:
  planner: astar
  planner_kwargs: {coordinated: true}
