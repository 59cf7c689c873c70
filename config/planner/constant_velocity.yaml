name: constant_velocity
params: {}
