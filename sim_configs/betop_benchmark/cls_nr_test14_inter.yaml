# @package _global_
# Preset: CLS-NR: closed loop, non-reactive (log-replay) agents
#         on Test14-Inter (1364 tokens, BeTop), nuPlan test split.
# Use:    +betop_benchmark=cls_nr_test14_inter planner=betop   (commands: sim_configs/README.md)
# The planner is left to the command line; the data root comes from NUPLAN_DATA_ROOT / NUPLAN_MAPS_ROOT.
defaults:
  - /simulation: closed_loop_nonreactive_agents
  - override /scenario_builder: nuplan_challenge
  - override /scenario_filter: test14_inter

betop_benchmark_name: cls_nr_test14_inter
