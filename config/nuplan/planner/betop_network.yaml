# BeTop over the network's own plans only, behind nuPlan's planner API (`planner=betop_network`):
# the core preset PRESETS["betop_network"] of betop_planner/planners/betop.py — the 36 branched plans
# ranked by confidence - lambda_m x C_k, C_k = the trunk's repulsive cost + (1 - PDM's short-term
# score of the plan's tracked rollout); no braked paths, no centreline candidates, no separate
# drivable-area term. Any other field of BeTopPlannerConfig may be added with a plus
# (+planner.betop_network.lambda_m=0.3); the values below are the preset's (tests/test_planner_yaml_defaults.py).
betop_network:
  _target_: betop_planner.nuplan.plugin.betop_planners.NuPlanBeTopNetworkPlanner
  _convert_: 'all'
  checkpoint: null
  map_radius: 200.0           # [m] map region converted for the core planner
  device: cpu
  num_threads: null
  brake_candidates: 0
  centreline_candidates: 0
  drivable_weight: 0.0
