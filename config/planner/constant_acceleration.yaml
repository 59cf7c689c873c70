name: constant_acceleration
params: {}
