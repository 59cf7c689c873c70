# @package _global_
# Preset: OLS: open loop, ego replays the log, the planner's trajectory is scored
#         on Test14-Hard (272 tokens, PlanTF), nuPlan test split.
# Use:    +betop_benchmark=ols_test14_hard planner=betop   (commands: sim_configs/README.md)
# The planner is left to the command line; the data root comes from NUPLAN_DATA_ROOT / NUPLAN_MAPS_ROOT.
defaults:
  - /simulation: open_loop_boxes
  - override /scenario_builder: nuplan_challenge
  - override /scenario_filter: test14_hard

betop_benchmark_name: ols_test14_hard
