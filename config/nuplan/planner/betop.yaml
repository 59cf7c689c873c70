# The BeTop planner (config/planner/betop.yaml) behind nuPlan's planner API, e.g.
# planner.betop.checkpoint=/path/to/best.pt planner.betop.cost.lambda_m=0.3.
# Every option and its default comes from the core config dataclasses (ConfigStore group
# planner_options, betop_planner/planners/option_nodes.py); this file adds only what nuPlan needs.
defaults:
  - /planner_options@betop: betop
  - _self_
betop:
  _target_: betop_planner.nuplan.plugin.betop_planners.NuPlanBeTopPlanner
  _convert_: 'all'
  checkpoint: null            # null: the core default ("shipped"); a relative path is also looked up in Hydra's original working directory
  map_radius: 200.0           # [m] map region converted for the core planner
