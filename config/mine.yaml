# `betop mine [overrides]`: the BeTop paper's Test14-Inter criterion over a scenario pool:
# PDMScore(constant acceleration) < gamma and PDMScore(log replay) >= 1 - gamma.
# The shipped Synthetic-Inter list (suite=inter) is `betop mine suite=inter_pool`'s output; its validation
# counterpart (suite=val_inter) is `betop mine suite=val_inter_pool`'s.
version: v1.0              # PDMScore version used for both planners
gamma: 0.1                 # the paper's threshold
suite: inter_pool          # the pool searched, ignored when `scenarios` is set
scenarios: null
workers: 2
resume: true
overwrite: false           # replace the rows of another configuration (e.g. another version) in output_dir
output_dir: results/mining/${suite}                 # per-planner PDMScore rows
out: ${output_dir}/synthetic_inter.yaml            # the mined list (.yaml or .json)
