# The core PDM-Closed (PDMClosedConfig: tuplan_garage's defaults, constant-velocity forecasts)
# behind nuPlan's planner API, e.g. planner.pdm_closed.proposal.headway_time=1.0.
# Every option and its default comes from the core config dataclasses (ConfigStore group
# planner_options, betop_planner/planners/option_nodes.py); this file adds only what nuPlan needs.
defaults:
  - /planner_options@pdm_closed: pdm_closed
  - _self_
pdm_closed:
  _target_: betop_planner.nuplan.plugin.betop_planners.NuPlanPDMClosedPlanner
  _convert_: 'all'
  map_radius: 200.0           # [m] map region converted for the core planner
