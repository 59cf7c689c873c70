# `betop render [overrides]`: simulate one scenario and draw it to a PNG (one frame) or GIF (the run).
defaults:
  - planner: betop
  - _self_

scenario: cut_in:0         # type:seed
challenge: closed_loop_nonreactive_agents
controller: two_stage
iteration: null            # a single frame at this iteration -> PNG; null -> GIF of the run
every: 2                   # GIF: draw every n-th iteration
output: renders/${scenario}.gif
