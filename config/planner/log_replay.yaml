name: log_replay
params: {}
