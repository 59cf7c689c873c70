# BeTop over the network's own plans only (config/planner/betop_network.yaml) behind nuPlan's
# planner API, e.g. planner.betop_network.checkpoint=/path/to/best.pt.
# Every option and its default comes from the core config dataclasses (ConfigStore group
# planner_options, betop_planner/planners/option_nodes.py); this file adds only what nuPlan needs.
defaults:
  - /planner_options@betop_network: betop_network
  - _self_
betop_network:
  _target_: betop_planner.nuplan.plugin.betop_planners.NuPlanBeTopNetworkPlanner
  _convert_: 'all'
  checkpoint: null            # null: the core default ("shipped"); a relative path is also looked up in Hydra's original working directory
  map_radius: 200.0           # [m] map region converted for the core planner
