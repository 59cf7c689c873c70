# BeTop over the network's own plans only: the 36 branched plans ranked by confidence - lambda_m x C_k,
# C_k = the trunk's repulsive cost + (1 - PDM's short-term score of the plan's tracked rollout).
# No braked paths, no centreline candidates, no separate drivable-area term (the preset in
# betop_planner/planners/betop.py, PRESETS["betop_network"]); every other option is the BeTop
# planner's (config/planner/betop.yaml) and may be added with a plus, e.g. +planner.params.lambda_m=0.3.
name: betop_network
params:
  checkpoint: shipped
  device: cpu
  num_threads: null
  brake_candidates: 0
  centreline_candidates: 0
  drivable_weight: 0.0
