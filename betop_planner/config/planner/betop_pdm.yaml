# BeTop-PDM: PDM-Closed with BeTopNet's agent predictions as its motion model.
# No checkpoint is shipped yet: pass one with planner.params.checkpoint=/path/to/model.pt
# Any PDM-Closed option (see pdm_closed.yaml / PDMClosedConfig) may be added here too.
name: betop_pdm
params:
  checkpoint: null
  device: cpu
  num_threads: null
  mode: top1            # top1 (most probable mode per agent) | joint (K_M interactive agents' joint modes)
  num_interactive: 4    # K_M
  num_joint: 6          # joint outcomes kept as alternative futures
  radius: null          # [m] drop agents farther than this (PDM's constant velocity uses 50)
  observation_modes: most_likely  # PDM-Closed: most_likely | all (use all with mode=joint)
