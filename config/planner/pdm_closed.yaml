name: pdm_closed
params: {}
