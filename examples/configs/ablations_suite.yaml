# Ablations the paper lists as future work, around ablation_base.yaml (experiment 3 with the A*
# expert at a target query rate of 0.1: ensemble 5, multi-agent A*, N=3). That reference point
# runs once, as ablation_base; ablation_ensemble_5, ablation_query_rate_010, ablation_astar_multi
# and ablation_agents_n3 are the same config and are left out here.
#   sb3-qmix benchmark examples/configs/ablations_suite.yaml --workers 2
#   sb3-qmix plot runs/ablations_suite
description: ensemble size, target query rate, single- vs multi-agent A*, number of agents
seeds: 5
experiments:
  - config: ablation_base.yaml
  - config: ablation_ensemble_3.yaml
  - config: ablation_ensemble_10.yaml
  - config: ablation_query_rate_005.yaml
  - config: ablation_query_rate_020.yaml
  - config: ablation_astar_single.yaml
  - config: ablation_agents_n5.yaml
  - config: ablation_agents_n8.yaml
  # QMIX without the expert at N=5 and N=8, for the agents ablation (N=3: exp2_qmix_attn)
  - config: exp2_qmix_attn.yaml
  - name: qmix_attn_n5
    config: exp2_qmix_attn.yaml
    overrides: {env_kwargs: {N: 5}}
  - name: qmix_attn_n8
    config: exp2_qmix_attn.yaml
    overrides: {env_kwargs: {N: 8}}
