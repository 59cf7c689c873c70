# The core IDM baseline behind nuPlan's planner API.
betop_core_idm:
  _target_: betop_planner.nuplan.plugin.planners.CorePlannerAdapter
  _convert_: 'all'
  planner_name: idm
  planner_params: {}          # fields of betop_planner.planners.idm_planner.IDMPlannerConfig
  map_radius: 200.0           # [m] map region converted for the core planner
