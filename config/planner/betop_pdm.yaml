# BeTop-PDM: PDM-Closed with BeTopNet's agent predictions as its motion model.
# checkpoint: "shipped" = the model inside the package (betop_planner/checkpoints/, model card beside it);
# or your own: planner.params.checkpoint=/path/to/best.pt
# Any PDM-Closed option (see pdm_closed.yaml / PDMClosedConfig) may be added here too.
name: betop_pdm
params:
  checkpoint: shipped
  device: cpu
  num_threads: null
  num_decoded_agents: null   # decode ego + the nearest k-1 agents only (others: constant velocity); null = all (paper)
  mode: top1            # top1 (most probable mode per agent) | joint (K_M interactive agents' joint modes)
  num_interactive: 4    # K_M
  num_joint: 6          # joint outcomes kept as alternative futures
  radius: null          # [m] drop agents farther than this (PDM's constant velocity uses 50)
  no_reversing: true    # vehicles / cyclists never go back along their heading (false: the raw forecast)
  mean_off_route: true  # vehicles off ego's route lane: the mean of their modes (false: every agent's top-1)
  cap_off_route: all    # which of those vehicles never go faster than now: all | ahead (of ego's rear axle) | none
  observation_modes: most_likely  # PDM-Closed: most_likely | all (use all with mode=joint)
