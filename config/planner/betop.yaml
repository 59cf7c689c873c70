# BeTop planner: BeTopNet's 36 branched plans ranked by the contingency-branch scorer.
# checkpoint: "shipped" = the model inside the package (betop_planner/checkpoints/, model card beside it);
# or your own: planner.params.checkpoint=/path/to/best.pt
name: betop
params:
  checkpoint: shipped
  device: cpu
  num_threads: null
  num_decoded_agents: null   # decode ego + the nearest k-1 agents only (others: constant velocity); null = all (paper)
  scoring: contingency        # contingency (paper) | pdm (authors' released planner)
  lambda_m: 0.5               # score = confidence - lambda_m * short-term cost
  drivable_weight: 2.0        # C_k += this x off-road share of the plan's tracked rollout (0 = the repulsive cost only)
  drivable_steps: 40          # steps of each plan's tracked rollout (LQR + bicycle) checked
  pdm_cost_weight: 1.0        # C_k += this x (1 - PDM score of the tracked rollout against the model's forecast)
  brake_candidates: 6         # also score the paths of the 6 most confident plans braked to a stop, each where its plan collides (0 = the model's plans only)
  brake_decel: 1.5            # [m/s^2] their deceleration
  centreline_candidates: 6    # also score the speed profiles of the 6 most confident plans along the route's centreline, where it holds their 8 s travel (0 = none)
  repulsive_radius: 3.0       # [m] phi = 1 / (1 + d) cut-off on the ego-box vs agent-box clearance, the training loss's (authors' 3 m); null = none
  num_interactive: 4          # K_M
  pdm_top_k: 10               # pdm scoring: plans simulated and scored
  pdm_confidence_weight: 0.3  # pdm scoring: PDM score + w * softmax(confidence)
  pdm_steps: 40               # pdm scoring: 4 s at 0.1 s
  pdm_motion_mode: top1       # top1 | joint (the forecast of pdm scoring and of pdm_cost_weight's term)
  pdm_observation_modes: most_likely  # most_likely | all
  imminent_steps: 10          # safety net: all trunks within imminent_distance of an agent in 1 s -> brake
  imminent_distance: 0.2      # [m] footprint gap; 0 disables the check (0.6.x: 0.5)
  emergency_decel: 4.05       # [m/s^2]
  strict: false
