# the core PDM-Closed (PDMClosedConfig, tuplan_garage's defaults), e.g. planner.pdm_closed.proposal.headway_time=1.0, behind nuPlan's planner API. The options and their defaults come from the core config
# dataclasses (ConfigStore group planner_options, betop_planner/planners/option_nodes.py); this file
# only adds what nuPlan needs.
defaults:
  - /planner_options@pdm_closed: pdm_closed
  - _self_
pdm_closed:
  _target_: betop_planner.nuplan.plugin.betop_planners.NuPlanPDMClosedPlanner
  _convert_: 'all'
  map_radius: 200.0           # [m] map region converted for the core planner
