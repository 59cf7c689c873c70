# BeTop planner: BeTopNet's 36 branched plans with the braked and centreline candidates, ranked by the
# contingency-branch scorer. Options: the fields of BeTopPlannerConfig (betop_planner/planners/betop/config.py),
# their defaults there; e.g. planner.params.checkpoint=/path/to/best.pt ("shipped" = the model in the package),
# planner.params.num_threads=1, planner.params.cost.lambda_m=0.3, planner.params.candidates.centreline=0.
defaults:
  - /planner_options@params: betop
  - _self_
name: betop
