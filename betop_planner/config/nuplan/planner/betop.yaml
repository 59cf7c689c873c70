# BeTopNet planner through the same adapter. It instantiates once the core registers a planner
# named "betop" (betop_planner.planners.registry.register_planner); until then instantiation
# raises "unknown planner 'betop'".
betop:
  _target_: betop_planner.nuplan.planners.CorePlannerAdapter
  _convert_: 'all'
  planner_name: betop
  planner_params: {}
  map_radius: 200.0
