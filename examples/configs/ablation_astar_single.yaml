# Ablation: single-agent A*, as the paper's expert ("plans for individual agents, one at a time,
# no global decisions"). AStarPlanner has no single-agent switch; conflict_penalty 0 makes the
# reserved cells of other agents free, so each agent's path is planned as if it were alone. The
# goal assignment (Hungarian method) stays joint.
base: exp3_qmix_astar.yaml
description: exp3 with independent single-agent A* (conflict_penalty 0)
expert:
  planner: astar
  planner_kwargs: {conflict_penalty: 0.0}
