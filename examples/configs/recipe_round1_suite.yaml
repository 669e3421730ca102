# Which way of learning from the A* expert pays? Each arm adds one mechanism to the recipe_base
# run (MlpPolicy, defaults, ensemble 5, 100k steps); every arm is paired by seed with `plain`.
#   sb3-qmix benchmark examples/configs/recipe_round1_suite.yaml --workers 2
#   sb3-qmix plot runs/recipe_round1_suite
description: expert recipe sweep - gate, DQfD (margin + batch share + protected slots), expert warm-up, jump start
seeds: 2
experiments:
  - name: plain
    config: recipe_base.yaml
  # the uncertainty gate alone at 20% of the steps (the best arm of the earlier ablations)
  - name: gate20
    config: recipe_base.yaml
    overrides: {expert: {planner: astar, target_query_rate: 0.2, max_query_fraction: 0.25}}
  # + DQfD: margin loss on expert steps, a quarter of every minibatch from expert episodes, protected slots
  - name: gate20_dqfd
    config: recipe_base.yaml
    overrides:
      expert: {planner: astar, target_query_rate: 0.2, max_query_fraction: 0.25,
               margin_loss_weight: 1.0, expert_batch_share: 0.25, protected_fraction: 0.25}
  # + the first 10k steps played by the expert instead of random actions
  - name: warmup_dqfd
    config: recipe_base.yaml
    overrides:
      expert: {planner: astar, target_query_rate: 0.2, max_query_fraction: 0.25,
               margin_loss_weight: 1.0, expert_batch_share: 0.25, protected_fraction: 0.25,
               warmup_steps: 10_000, warmup_expert_fraction: 1.0}
  # + JSRL: the expert plays the first h ~ U{0..h_max} steps, h_max from 25 to 0 over half the run
  - name: jsrl_dqfd
    config: recipe_base.yaml
    overrides:
      expert: {planner: astar, target_query_rate: 0.2, max_query_fraction: 0.25,
               margin_loss_weight: 1.0, expert_batch_share: 0.25, protected_fraction: 0.25,
               jump_start_steps: 25, jump_start_fraction: 0.5}
  - name: all
    config: recipe_base.yaml
    overrides:
      expert: {planner: astar, target_query_rate: 0.2, max_query_fraction: 0.25,
               margin_loss_weight: 1.0, expert_batch_share: 0.25, protected_fraction: 0.25,
               warmup_steps: 10_000, warmup_expert_fraction: 1.0, jump_start_steps: 25, jump_start_fraction: 0.5}
