# Ablation: single-agent A*, as the paper's expert ("plans for individual agents, one at a time,
# no global decisions"): AStarPlanner(coordinated=False) sends every agent to its nearest
# landmark and plans it alone, blind to the others.
base: ablation_base.yaml
description: ablation_base with the paper's single-agent A* (coordinated false)
expert:
  planner: astar
  planner_kwargs: {coordinated: false}
