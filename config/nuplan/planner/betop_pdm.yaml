# BeTop-PDM: PDM-Closed with BeTopNet's agent predictions as its motion model, behind nuPlan's
# planner API. Fields: betop_planner.planners.pdm.betop_motion_model.BeTopMotionModelConfig (below,
# its defaults) plus any field of betop_planner.planners.pdm.pdm_closed.PDMClosedConfig, e.g.
# +planner.betop_pdm.proposal.headway_time=1.0. checkpoint: null -> the core config's default.
betop_pdm:
  _target_: betop_planner.nuplan.plugin.betop_planners.NuPlanBeTopPDMPlanner
  _convert_: 'all'
  checkpoint: null
  map_radius: 200.0           # [m]
  device: cpu
  num_threads: null
  num_decoded_agents: null    # decode ego + the nearest k-1 agents only (others: constant velocity); null = all
  mode: top1                  # top1 | joint (K_M interactive agents' joint modes)
  num_interactive: 4          # K_M
  num_joint: 6
  radius: null                # [m] drop agents farther than this (null: keep all)
  no_reversing: true          # vehicles / cyclists never go back along their heading (false: the raw forecast)
  mean_off_route: true        # vehicles off ego's route lane: the mean of their modes (false: every agent's top-1)
  cap_off_route: all          # which of those vehicles never go faster than now: all | ahead (of ego's rear axle) | none
  observation_modes: most_likely  # PDM-Closed field: most_likely | all (use all with mode=joint)
