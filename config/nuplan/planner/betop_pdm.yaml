# BeTop-PDM (config/planner/betop_pdm.yaml) behind nuPlan's planner API, e.g.
# planner.betop_pdm.forecast.mode=joint planner.betop_pdm.proposal.headway_time=1.0.
# Every option and its default comes from the core config dataclasses (ConfigStore group
# planner_options, betop_planner/planners/option_nodes.py); this file adds only what nuPlan needs.
defaults:
  - /planner_options@betop_pdm: betop_pdm
  - _self_
betop_pdm:
  _target_: betop_planner.nuplan.plugin.betop_planners.NuPlanBeTopPDMPlanner
  _convert_: 'all'
  checkpoint: null            # null: the core default ("shipped"); a relative path is also looked up in Hydra's original working directory
  map_radius: 200.0           # [m] map region converted for the core planner
