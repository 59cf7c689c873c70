# The core constant-velocity baseline behind nuPlan's planner API.
betop_core_constant_velocity:
  _target_: betop_planner.nuplan.plugin.planners.CorePlannerAdapter
  _convert_: 'all'
  planner_name: constant_velocity
  planner_params: {}
  map_radius: 200.0
