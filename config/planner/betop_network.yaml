# BeTop over the network's own plans only: the 36 branched plans ranked by confidence - lambda_m x C_k,
# C_k = the trunk's repulsive cost + (1 - PDM's short-term score of the plan's tracked rollout); no braked
# paths, no centreline candidates, no separate drivable-area term (PRESETS["betop_network"] in
# betop_planner/planners/betop/config.py). Every option is the BeTop planner's (config/planner/betop.yaml).
defaults:
  - /planner_options@params: betop_network
  - _self_
name: betop_network
