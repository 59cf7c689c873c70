# Synthetic-Inter: the BeTop paper's Test14-Inter criterion (appendix) applied to the held-out pool
# inter_pool (seeds 10000-10079 of every synthetic scenario type). Written by
#   betop mine suite=inter_pool
# (PDMScore v1.0 at each scenario's start; the expert is scored only where constant acceleration fails).
criterion: PDMScore(constant_acceleration) < 0.1 and PDMScore(log_replay) >= 0.9
gamma: 0.1
pdm_score_version: v1.0
num_candidates: 880
scenarios:
- scenario_type: unsignalized_intersection
  seed: 10018
  cav_score: 0.0
  expert_score: 0.9735235145420224
- scenario_type: unsignalized_intersection
  seed: 10025
  cav_score: 0.0
  expert_score: 0.9765517336870376
- scenario_type: unsignalized_intersection
  seed: 10030
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: unsignalized_intersection
  seed: 10042
  cav_score: 0.0
  expert_score: 0.9723276374318516
- scenario_type: unsignalized_intersection
  seed: 10044
  cav_score: 0.0
  expert_score: 0.9833030550753858
- scenario_type: unsignalized_intersection
  seed: 10045
  cav_score: 0.0
  expert_score: 0.9893481955880672
- scenario_type: unsignalized_intersection
  seed: 10051
  cav_score: 0.0
  expert_score: 0.9712708274227987
- scenario_type: unsignalized_intersection
  seed: 10054
  cav_score: 0.0
  expert_score: 0.9360854850681634
- scenario_type: unsignalized_intersection
  seed: 10059
  cav_score: 0.0
  expert_score: 0.9545232193224639
- scenario_type: unsignalized_intersection
  seed: 10072
  cav_score: 0.0
  expert_score: 0.9715382115709271
- scenario_type: unsignalized_intersection
  seed: 10077
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: unsignalized_intersection
  seed: 10078
  cav_score: 0.0
  expert_score: 0.9840373622016294
- scenario_type: signalized_intersection
  seed: 10002
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: signalized_intersection
  seed: 10003
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: signalized_intersection
  seed: 10005
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: signalized_intersection
  seed: 10021
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: signalized_intersection
  seed: 10036
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: signalized_intersection
  seed: 10038
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: signalized_intersection
  seed: 10047
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: signalized_intersection
  seed: 10066
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: signalized_intersection
  seed: 10077
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: zipper_merge
  seed: 10000
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: zipper_merge
  seed: 10004
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: zipper_merge
  seed: 10011
  cav_score: 0.0
  expert_score: 0.9954547258913274
- scenario_type: zipper_merge
  seed: 10013
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: zipper_merge
  seed: 10017
  cav_score: 0.0
  expert_score: 0.9822557943144389
- scenario_type: zipper_merge
  seed: 10018
  cav_score: 0.0
  expert_score: 0.9898747072318078
- scenario_type: zipper_merge
  seed: 10021
  cav_score: 0.0
  expert_score: 0.9238030801349132
- scenario_type: zipper_merge
  seed: 10023
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: zipper_merge
  seed: 10024
  cav_score: 0.0
  expert_score: 0.9260213987146416
- scenario_type: zipper_merge
  seed: 10026
  cav_score: 0.0
  expert_score: 0.9228202727795726
- scenario_type: zipper_merge
  seed: 10027
  cav_score: 0.0
  expert_score: 0.9376941935257248
- scenario_type: zipper_merge
  seed: 10028
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: zipper_merge
  seed: 10033
  cav_score: 0.0
  expert_score: 0.9325509996874203
- scenario_type: zipper_merge
  seed: 10036
  cav_score: 0.0
  expert_score: 0.9922967441057168
- scenario_type: zipper_merge
  seed: 10038
  cav_score: 0.0
  expert_score: 0.9568439347934037
- scenario_type: zipper_merge
  seed: 10040
  cav_score: 0.0
  expert_score: 0.9836698724907916
- scenario_type: zipper_merge
  seed: 10041
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: zipper_merge
  seed: 10042
  cav_score: 0.0
  expert_score: 0.9263119320002229
- scenario_type: zipper_merge
  seed: 10043
  cav_score: 0.0
  expert_score: 0.9964778090408775
- scenario_type: zipper_merge
  seed: 10044
  cav_score: 0.0
  expert_score: 0.9885121971810561
- scenario_type: zipper_merge
  seed: 10051
  cav_score: 0.0
  expert_score: 0.929241558245649
- scenario_type: zipper_merge
  seed: 10052
  cav_score: 0.0
  expert_score: 0.9890512852145639
- scenario_type: zipper_merge
  seed: 10058
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: zipper_merge
  seed: 10059
  cav_score: 0.0
  expert_score: 0.9284609962493554
- scenario_type: zipper_merge
  seed: 10060
  cav_score: 0.0
  expert_score: 0.9433974508926202
- scenario_type: zipper_merge
  seed: 10061
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: zipper_merge
  seed: 10067
  cav_score: 0.0
  expert_score: 0.955742662906007
- scenario_type: zipper_merge
  seed: 10068
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: zipper_merge
  seed: 10072
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: zipper_merge
  seed: 10073
  cav_score: 0.0
  expert_score: 0.9751265208451002
- scenario_type: zipper_merge
  seed: 10075
  cav_score: 0.0
  expert_score: 0.9918710711381012
- scenario_type: zipper_merge
  seed: 10076
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: zipper_merge
  seed: 10077
  cav_score: 0.0
  expert_score: 0.9314838265763078
- scenario_type: stop_and_go
  seed: 10005
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: stop_and_go
  seed: 10008
  cav_score: 0.0
  expert_score: 0.9388182920025523
- scenario_type: stop_and_go
  seed: 10021
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: stop_and_go
  seed: 10050
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: stop_and_go
  seed: 10079
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: cyclist_alongside
  seed: 10007
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: cyclist_alongside
  seed: 10008
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: cyclist_alongside
  seed: 10012
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: cyclist_alongside
  seed: 10018
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: cyclist_alongside
  seed: 10023
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: cyclist_alongside
  seed: 10033
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: cyclist_alongside
  seed: 10043
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: cyclist_alongside
  seed: 10064
  cav_score: 0.0
  expert_score: 0.9925862544412811
