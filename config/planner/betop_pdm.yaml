# BeTop-PDM: PDM-Closed with BeTopNet's agent predictions as its motion model. Options: the fields of
# BeTopMotionModelConfig (betop_planner/planners/betop/config.py; e.g. planner.params.forecast.mode=joint)
# and of PDMClosedConfig (betop_planner/planners/pdm/pdm_closed.py; e.g. planner.params.proposal.headway_time=1.0).
defaults:
  - /planner_options@params: betop_pdm
  - _self_
name: betop_pdm
