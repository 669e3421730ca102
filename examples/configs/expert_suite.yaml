# Does expert exploration pay? Three arms paired by seed, at what a user writes:
#   plain:          QMIX("AttnPolicy", "simple_spread_v3", ensemble_size=5).learn(200_000)
#   astar:          ... .learn(200_000, callback=ExpertExplorationCallback(AStarPlanner()))
#   random_control: ... .learn(200_000, callback=ExpertExplorationCallback(RandomPlanner()))
# The expert arms use the callback's defaults (the recipe of docs/guide/expert.md).
#   sb3-qmix benchmark examples/configs/expert_suite.yaml --workers 2
#   python benchmarks/paired.py runs/expert_suite --baseline plain --pairs astar:random_control
#   sb3-qmix plot runs/expert_suite
description: QMIX AttnPolicy at the defaults, with and without the A* expert recipe, and its random control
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
