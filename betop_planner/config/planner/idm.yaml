name: idm
params: {}
