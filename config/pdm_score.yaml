# `betop pdm_score [overrides]`: PDMScore at each scenario's start, as the BeTop paper scores Test14-Inter.
# The planner plans once at iteration 0; its trajectory is simulated 4 s with LQR + kinematic bicycle
# against the logged (non-reactive) agents and scored with the PDM scorer beside PDM-Closed (the
# progress reference). E.g. `betop pdm_score planner=pdm_closed suite=inter version=v1.1`.
defaults:
  - planner: idm
  - _self_

version: v1.0              # v1.0 (navsim v1.0: DDC multiplier, 0.1 m progress threshold) or v1.1
suite: test                # a named suite, ignored when `scenarios` is set
scenarios: null            # explicit list, as in `betop simulate`
workers: 2
resume: true               # reuse per-scenario rows already in output_dir (true / false / yes / no)
overwrite: false           # replace the rows of another configuration in output_dir instead of refusing the folder
# a suite's folder is named after the suite, an explicit `scenarios` list's after the list (custom_<hash>)
output_dir: results/${planner.name}/pdm_score_${version}/${betop_scenario_set:${suite},${scenarios}}
