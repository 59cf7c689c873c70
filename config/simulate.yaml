# `betop simulate [overrides]`: run a planner over synthetic scenarios in the built-in simulator.
# Any key can be overridden Hydra-style, e.g. `betop simulate planner=constant_velocity challenge=cls_r suite=mini`.
defaults:
  - planner: betop
  - _self_

challenge: closed_loop_nonreactive_agents  # or closed_loop_reactive_agents, open_loop_boxes (short: cls_nr, cls_r, ols)
suite: test                # a named suite (see `betop scenarios`), ignored when `scenarios` is set
scenarios: null            # explicit list / ranges, e.g. "cut_in:0-9,stop_and_go:3"
controller: two_stage      # two_stage (LQR + kinematic bicycle, nuPlan's default) or perfect_tracking
workers: 2                 # processes; the planner is built once per worker
resume: true               # reuse per-scenario results already in output_dir (true / false / yes / no)
overwrite: false           # replace the rows of another configuration in output_dir instead of refusing the folder
# a suite's folder is named after the suite, an explicit `scenarios` list's after the list (custom_<hash>)
output_dir: results/${planner.name}/${challenge}/${betop_scenario_set:${suite},${scenarios}}
