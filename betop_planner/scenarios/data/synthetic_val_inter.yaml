# Synthetic-Inter's validation counterpart: the BeTop paper's Test14-Inter criterion (appendix) applied to
# val_inter_pool (seeds 20000-20239 of every synthetic scenario type, outside every other suite: tuning on
# it is allowed). Written by
#   betop mine suite=val_inter_pool
# (PDMScore v1.0 at each scenario's start; the expert is scored only where constant acceleration fails).
criterion: PDMScore(constant_acceleration) < 0.1 and PDMScore(log_replay) >= 0.9
gamma: 0.1
pdm_score_version: v1.0
num_candidates: 2640
scenarios:
- scenario_type: unprotected_left_turn
  seed: 20151
  cav_score: 0.0
  expert_score: 0.9280520572723328
- scenario_type: unprotected_left_turn
  seed: 20238
  cav_score: 0.0
  expert_score: 0.9333609943968623
- scenario_type: unsignalized_intersection
  seed: 20000
  cav_score: 0.0
  expert_score: 0.971191671592786
- scenario_type: unsignalized_intersection
  seed: 20014
  cav_score: 0.0
  expert_score: 0.9358094368003075
- scenario_type: unsignalized_intersection
  seed: 20024
  cav_score: 0.0
  expert_score: 0.9617999998713479
- scenario_type: unsignalized_intersection
  seed: 20100
  cav_score: 0.0
  expert_score: 0.900751999876353
- scenario_type: unsignalized_intersection
  seed: 20105
  cav_score: 0.0
  expert_score: 0.9837775250674919
- scenario_type: unsignalized_intersection
  seed: 20122
  cav_score: 0.0
  expert_score: 0.9823861008750883
- scenario_type: unsignalized_intersection
  seed: 20123
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: unsignalized_intersection
  seed: 20129
  cav_score: 0.0
  expert_score: 0.9742541669163988
- scenario_type: unsignalized_intersection
  seed: 20150
  cav_score: 0.0
  expert_score: 0.9999063495075133
- scenario_type: unsignalized_intersection
  seed: 20153
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: unsignalized_intersection
  seed: 20161
  cav_score: 0.0
  expert_score: 0.9590056469969531
- scenario_type: unsignalized_intersection
  seed: 20162
  cav_score: 0.0
  expert_score: 0.9885323362242572
- scenario_type: unsignalized_intersection
  seed: 20179
  cav_score: 0.0
  expert_score: 0.9619266673220533
- scenario_type: unsignalized_intersection
  seed: 20182
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: unsignalized_intersection
  seed: 20184
  cav_score: 0.0
  expert_score: 0.963293144044231
- scenario_type: unsignalized_intersection
  seed: 20223
  cav_score: 0.0
  expert_score: 0.9947479167910087
- scenario_type: unsignalized_intersection
  seed: 20225
  cav_score: 0.0
  expert_score: 0.9503336215980015
- scenario_type: signalized_intersection
  seed: 20004
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: signalized_intersection
  seed: 20005
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: signalized_intersection
  seed: 20009
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: signalized_intersection
  seed: 20015
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: signalized_intersection
  seed: 20016
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: signalized_intersection
  seed: 20023
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: signalized_intersection
  seed: 20033
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: signalized_intersection
  seed: 20034
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: signalized_intersection
  seed: 20046
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: signalized_intersection
  seed: 20049
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: signalized_intersection
  seed: 20062
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: signalized_intersection
  seed: 20066
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: signalized_intersection
  seed: 20078
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: signalized_intersection
  seed: 20083
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: signalized_intersection
  seed: 20093
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: signalized_intersection
  seed: 20097
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: signalized_intersection
  seed: 20099
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: signalized_intersection
  seed: 20100
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: signalized_intersection
  seed: 20108
  cav_score: 0.0
  expert_score: 0.9437820032744527
- scenario_type: signalized_intersection
  seed: 20125
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: signalized_intersection
  seed: 20129
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: signalized_intersection
  seed: 20138
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: signalized_intersection
  seed: 20158
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: signalized_intersection
  seed: 20162
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: signalized_intersection
  seed: 20168
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: signalized_intersection
  seed: 20187
  cav_score: 0.0
  expert_score: 0.9107335196902048
- scenario_type: signalized_intersection
  seed: 20189
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: signalized_intersection
  seed: 20192
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: signalized_intersection
  seed: 20196
  cav_score: 0.0
  expert_score: 0.9681956328999659
- scenario_type: signalized_intersection
  seed: 20198
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: signalized_intersection
  seed: 20200
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: signalized_intersection
  seed: 20203
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: signalized_intersection
  seed: 20209
  cav_score: 0.0
  expert_score: 0.9539576038416753
- scenario_type: signalized_intersection
  seed: 20210
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: signalized_intersection
  seed: 20214
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: zipper_merge
  seed: 20002
  cav_score: 0.0
  expert_score: 0.9379701013846292
- scenario_type: zipper_merge
  seed: 20004
  cav_score: 0.0
  expert_score: 0.9380824462224501
- scenario_type: zipper_merge
  seed: 20006
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: zipper_merge
  seed: 20009
  cav_score: 0.0
  expert_score: 0.986019349512428
- scenario_type: zipper_merge
  seed: 20010
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: zipper_merge
  seed: 20012
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: zipper_merge
  seed: 20014
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: zipper_merge
  seed: 20015
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: zipper_merge
  seed: 20016
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: zipper_merge
  seed: 20018
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: zipper_merge
  seed: 20019
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: zipper_merge
  seed: 20020
  cav_score: 0.0
  expert_score: 0.9412875957998724
- scenario_type: zipper_merge
  seed: 20021
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: zipper_merge
  seed: 20025
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: zipper_merge
  seed: 20027
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: zipper_merge
  seed: 20028
  cav_score: 0.0
  expert_score: 0.9499939276157093
- scenario_type: zipper_merge
  seed: 20029
  cav_score: 0.0
  expert_score: 0.9126426886076217
- scenario_type: zipper_merge
  seed: 20030
  cav_score: 0.0
  expert_score: 0.9692177280049247
- scenario_type: zipper_merge
  seed: 20031
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: zipper_merge
  seed: 20033
  cav_score: 0.0
  expert_score: 0.9327291485282944
- scenario_type: zipper_merge
  seed: 20034
  cav_score: 0.0
  expert_score: 0.9642418258427102
- scenario_type: zipper_merge
  seed: 20041
  cav_score: 0.0
  expert_score: 0.9244058512014949
- scenario_type: zipper_merge
  seed: 20042
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: zipper_merge
  seed: 20046
  cav_score: 0.0
  expert_score: 0.9783667009967711
- scenario_type: zipper_merge
  seed: 20048
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: zipper_merge
  seed: 20050
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: zipper_merge
  seed: 20053
  cav_score: 0.0
  expert_score: 0.9607641948433994
- scenario_type: zipper_merge
  seed: 20056
  cav_score: 0.0
  expert_score: 0.9203915987035743
- scenario_type: zipper_merge
  seed: 20057
  cav_score: 0.0
  expert_score: 0.9473183656271801
- scenario_type: zipper_merge
  seed: 20058
  cav_score: 0.0
  expert_score: 0.9059302432957068
- scenario_type: zipper_merge
  seed: 20059
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: zipper_merge
  seed: 20060
  cav_score: 0.0
  expert_score: 0.9334168981746194
- scenario_type: zipper_merge
  seed: 20062
  cav_score: 0.0
  expert_score: 0.9619594311066576
- scenario_type: zipper_merge
  seed: 20064
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: zipper_merge
  seed: 20066
  cav_score: 0.0
  expert_score: 0.900687041122379
- scenario_type: zipper_merge
  seed: 20067
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: zipper_merge
  seed: 20068
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: zipper_merge
  seed: 20072
  cav_score: 0.0
  expert_score: 0.9381686323361862
- scenario_type: zipper_merge
  seed: 20074
  cav_score: 0.0
  expert_score: 0.9491281170221795
- scenario_type: zipper_merge
  seed: 20079
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: zipper_merge
  seed: 20081
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: zipper_merge
  seed: 20087
  cav_score: 0.0
  expert_score: 0.9864379941258116
- scenario_type: zipper_merge
  seed: 20088
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: zipper_merge
  seed: 20090
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: zipper_merge
  seed: 20091
  cav_score: 0.0
  expert_score: 0.9175829205316767
- scenario_type: zipper_merge
  seed: 20092
  cav_score: 0.0
  expert_score: 0.9482447371225661
- scenario_type: zipper_merge
  seed: 20098
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: zipper_merge
  seed: 20102
  cav_score: 0.0
  expert_score: 0.9438336169342038
- scenario_type: zipper_merge
  seed: 20103
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: zipper_merge
  seed: 20104
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: zipper_merge
  seed: 20106
  cav_score: 0.0
  expert_score: 0.9202671667454613
- scenario_type: zipper_merge
  seed: 20110
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: zipper_merge
  seed: 20112
  cav_score: 0.0
  expert_score: 0.9718908808198364
- scenario_type: zipper_merge
  seed: 20113
  cav_score: 0.0
  expert_score: 0.9086690881179248
- scenario_type: zipper_merge
  seed: 20118
  cav_score: 0.0
  expert_score: 0.992980851686843
- scenario_type: zipper_merge
  seed: 20120
  cav_score: 0.0
  expert_score: 0.9181911147691243
- scenario_type: zipper_merge
  seed: 20121
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: zipper_merge
  seed: 20123
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: zipper_merge
  seed: 20124
  cav_score: 0.0
  expert_score: 0.9968625873329365
- scenario_type: zipper_merge
  seed: 20126
  cav_score: 0.0
  expert_score: 0.988307965737893
- scenario_type: zipper_merge
  seed: 20127
  cav_score: 0.0
  expert_score: 0.9883001323522356
- scenario_type: zipper_merge
  seed: 20129
  cav_score: 0.0
  expert_score: 0.9056833315542057
- scenario_type: zipper_merge
  seed: 20130
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: zipper_merge
  seed: 20131
  cav_score: 0.0
  expert_score: 0.9262942411719216
- scenario_type: zipper_merge
  seed: 20133
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: zipper_merge
  seed: 20136
  cav_score: 0.0
  expert_score: 0.9011965354689794
- scenario_type: zipper_merge
  seed: 20138
  cav_score: 0.0
  expert_score: 0.912155496215373
- scenario_type: zipper_merge
  seed: 20140
  cav_score: 0.0
  expert_score: 0.9316325995224064
- scenario_type: zipper_merge
  seed: 20141
  cav_score: 0.0
  expert_score: 0.9909007145188843
- scenario_type: zipper_merge
  seed: 20142
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: zipper_merge
  seed: 20143
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: zipper_merge
  seed: 20144
  cav_score: 0.0
  expert_score: 0.9962858450324491
- scenario_type: zipper_merge
  seed: 20146
  cav_score: 0.0
  expert_score: 0.9494630992489849
- scenario_type: zipper_merge
  seed: 20148
  cav_score: 0.0
  expert_score: 0.9079069185326829
- scenario_type: zipper_merge
  seed: 20149
  cav_score: 0.0
  expert_score: 0.9859715825836718
- scenario_type: zipper_merge
  seed: 20153
  cav_score: 0.0
  expert_score: 0.9177130008220091
- scenario_type: zipper_merge
  seed: 20159
  cav_score: 0.0
  expert_score: 0.9265936489110685
- scenario_type: zipper_merge
  seed: 20160
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: zipper_merge
  seed: 20163
  cav_score: 0.0
  expert_score: 0.9530730129862658
- scenario_type: zipper_merge
  seed: 20166
  cav_score: 0.0
  expert_score: 0.9276828044590033
- scenario_type: zipper_merge
  seed: 20167
  cav_score: 0.0
  expert_score: 0.9571088901832923
- scenario_type: zipper_merge
  seed: 20169
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: zipper_merge
  seed: 20170
  cav_score: 0.0
  expert_score: 0.9536185276792258
- scenario_type: zipper_merge
  seed: 20171
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: zipper_merge
  seed: 20172
  cav_score: 0.0
  expert_score: 0.9297938377185712
- scenario_type: zipper_merge
  seed: 20175
  cav_score: 0.0
  expert_score: 0.911596559603301
- scenario_type: zipper_merge
  seed: 20176
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: zipper_merge
  seed: 20177
  cav_score: 0.0
  expert_score: 0.9335497055622385
- scenario_type: zipper_merge
  seed: 20180
  cav_score: 0.0
  expert_score: 0.9140058327070658
- scenario_type: zipper_merge
  seed: 20182
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: zipper_merge
  seed: 20183
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: zipper_merge
  seed: 20184
  cav_score: 0.0
  expert_score: 0.9106234629811681
- scenario_type: zipper_merge
  seed: 20186
  cav_score: 0.0
  expert_score: 0.960516077492947
- scenario_type: zipper_merge
  seed: 20188
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: zipper_merge
  seed: 20191
  cav_score: 0.0
  expert_score: 0.902022788851097
- scenario_type: zipper_merge
  seed: 20192
  cav_score: 0.0
  expert_score: 0.9297886192003105
- scenario_type: zipper_merge
  seed: 20194
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: zipper_merge
  seed: 20195
  cav_score: 0.0
  expert_score: 0.9620985960634213
- scenario_type: zipper_merge
  seed: 20199
  cav_score: 0.0
  expert_score: 0.9254316022241666
- scenario_type: zipper_merge
  seed: 20201
  cav_score: 0.0
  expert_score: 0.9118367566522213
- scenario_type: zipper_merge
  seed: 20202
  cav_score: 0.0
  expert_score: 0.9340781517991159
- scenario_type: zipper_merge
  seed: 20207
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: zipper_merge
  seed: 20209
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: zipper_merge
  seed: 20210
  cav_score: 0.0
  expert_score: 0.9543759825851099
- scenario_type: zipper_merge
  seed: 20213
  cav_score: 0.0
  expert_score: 0.9620344954336778
- scenario_type: zipper_merge
  seed: 20215
  cav_score: 0.0
  expert_score: 0.908151667651114
- scenario_type: zipper_merge
  seed: 20220
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: zipper_merge
  seed: 20228
  cav_score: 0.0
  expert_score: 0.9854144389747684
- scenario_type: zipper_merge
  seed: 20231
  cav_score: 0.0
  expert_score: 0.9839092775423856
- scenario_type: zipper_merge
  seed: 20233
  cav_score: 0.0
  expert_score: 0.9081982631242491
- scenario_type: zipper_merge
  seed: 20236
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: zipper_merge
  seed: 20237
  cav_score: 0.0
  expert_score: 0.9980702862070228
- scenario_type: zipper_merge
  seed: 20238
  cav_score: 0.0
  expert_score: 0.994832404493314
- scenario_type: stop_and_go
  seed: 20009
  cav_score: 0.0
  expert_score: 0.9547976403907054
- scenario_type: stop_and_go
  seed: 20027
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: stop_and_go
  seed: 20031
  cav_score: 0.0
  expert_score: 0.9700581445430112
- scenario_type: stop_and_go
  seed: 20049
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: stop_and_go
  seed: 20103
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: stop_and_go
  seed: 20117
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: stop_and_go
  seed: 20133
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: stop_and_go
  seed: 20168
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: stop_and_go
  seed: 20174
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: stop_and_go
  seed: 20182
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: stop_and_go
  seed: 20197
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: pedestrian_crossing
  seed: 20133
  cav_score: 0.0
  expert_score: 0.9511506948213525
- scenario_type: cyclist_alongside
  seed: 20003
  cav_score: 0.0
  expert_score: 0.9934586858495482
- scenario_type: cyclist_alongside
  seed: 20010
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: cyclist_alongside
  seed: 20011
  cav_score: 0.0
  expert_score: 0.9772412426142635
- scenario_type: cyclist_alongside
  seed: 20017
  cav_score: 0.0
  expert_score: 0.9741571356099629
- scenario_type: cyclist_alongside
  seed: 20020
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: cyclist_alongside
  seed: 20052
  cav_score: 0.0
  expert_score: 0.9816916291558
- scenario_type: cyclist_alongside
  seed: 20070
  cav_score: 0.0
  expert_score: 0.9817050692109667
- scenario_type: cyclist_alongside
  seed: 20075
  cav_score: 0.0
  expert_score: 0.9756313046489776
- scenario_type: cyclist_alongside
  seed: 20086
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: cyclist_alongside
  seed: 20109
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: cyclist_alongside
  seed: 20124
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: cyclist_alongside
  seed: 20125
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: cyclist_alongside
  seed: 20131
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: cyclist_alongside
  seed: 20138
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: cyclist_alongside
  seed: 20144
  cav_score: 0.0
  expert_score: 0.9922289338849271
- scenario_type: cyclist_alongside
  seed: 20161
  cav_score: 0.0
  expert_score: 0.9913284214430274
- scenario_type: cyclist_alongside
  seed: 20172
  cav_score: 0.0
  expert_score: 0.9666454962148059
- scenario_type: cyclist_alongside
  seed: 20191
  cav_score: 0.0
  expert_score: 0.9910360093869878
- scenario_type: cyclist_alongside
  seed: 20194
  cav_score: 0.0
  expert_score: 0.996943338995473
- scenario_type: cyclist_alongside
  seed: 20197
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: cyclist_alongside
  seed: 20210
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: cyclist_alongside
  seed: 20213
  cav_score: 0.0
  expert_score: 0.959979569684856
- scenario_type: cyclist_alongside
  seed: 20224
  cav_score: 0.0
  expert_score: 1.0
- scenario_type: cyclist_alongside
  seed: 20237
  cav_score: 0.0
  expert_score: 1.0
