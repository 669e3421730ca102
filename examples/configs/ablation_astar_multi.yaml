# Ablation: multi-agent A* (AStarPlanner's defaults: each agent's space-time path is planned
# around the paths reserved by the agents planned before it). Same as experiment 3.
base: exp3_qmix_astar.yaml
description: exp3 with multi-agent (prioritised, reservation-table) A*
expert:
  planner: astar
  planner_kwargs: {conflict_penalty: 5.0}
