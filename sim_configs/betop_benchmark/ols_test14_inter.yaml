# @package _global_
# Preset: OLS: open loop, ego replays the log, the planner's trajectory is scored
#         on Test14-Inter (1364 tokens, BeTop), nuPlan test split.
# Use:    +betop_benchmark=ols_test14_inter planner=betop   (commands: sim_configs/README.md)
# The planner is left to the command line; the data root comes from NUPLAN_DATA_ROOT / NUPLAN_MAPS_ROOT.
defaults:
  - /simulation: open_loop_boxes
  - override /scenario_builder: nuplan_challenge
  - override /scenario_filter: test14_inter

betop_benchmark_name: ols_test14_inter
