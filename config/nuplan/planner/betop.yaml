# BeTop planner (BeTopNet + contingency-branch scorer) behind nuPlan's planner API.
# Fields are those of betop_planner.planners.betop.BeTopPlannerConfig; the values below are its
# defaults (tests/test_planner_yaml_defaults.py checks they agree, without the devkit). checkpoint: null -> the core
# config's default checkpoint; override with planner.betop.checkpoint=/path/to/model.pt
betop:
  _target_: betop_planner.nuplan.plugin.betop_planners.NuPlanBeTopPlanner
  _convert_: 'all'
  checkpoint: null
  map_radius: 200.0           # [m] map region converted for the core planner
  device: cpu
  num_threads: null
  num_decoded_agents: null   # decode ego + the nearest k-1 agents only (others: constant velocity); null = all (paper)
  scoring: contingency        # contingency (paper) | pdm (authors' released planner)
  lambda_m: 0.5               # score = confidence - lambda_m * short-term cost
  drivable_weight: 2.0        # C_k += this x off-road share of the plan's tracked rollout
  drivable_steps: 40
  pdm_cost_weight: 1.0        # C_k += this x (1 - PDM score of the tracked rollout against the model's forecast)
  brake_candidates: 6         # also score the paths of the 6 most confident plans braked to a stop, each where its plan collides (0 = the model's plans only)
  brake_decel: 1.5            # [m/s^2] their deceleration
  centreline_candidates: 6    # also score the speed profiles of the 6 most confident plans along the route's centreline, where it holds their 8 s travel (0 = none)
  repulsive_radius: 3.0       # [m] the training loss's cut-off
  num_interactive: 4          # K_M
  pdm_top_k: 10
  pdm_confidence_weight: 0.3
  pdm_steps: 40
  pdm_motion_mode: top1       # top1 | joint (the forecast of pdm scoring and of pdm_cost_weight's term)
  pdm_observation_modes: most_likely
  imminent_steps: 10
  imminent_distance: 0.2      # [m] footprint gap; 0 disables the imminent-collision brake (0.6.x: 0.5)
  emergency_decel: 4.05       # [m/s^2]
  strict: false
