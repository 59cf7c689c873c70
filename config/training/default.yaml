# @package _global_
# `python -m betop_planner.app.train [overrides]`: cache -> BeTopNet training -> checkpoint.
# Any key can be overridden Hydra-style, e.g. `trainer.max_epochs=2 optimizer.lr=3e-4 augmentation.enabled=true`.
seed: 0                      # seeds torch / numpy / python and the data order (with the epoch)
output_dir: outputs/training # logs/, lightning/ (resume state), best.pt + best.md (model card)
resume: auto                 # auto: continue from output_dir/lightning/last.ckpt if present; null: fresh; or a path
init_from: null               # warm start: one of our checkpoints (best.pt, ...) with the same parameter shapes; the card records the lineage
command: null                # recorded in the model card; null records the process's argv

data:
  cache_dir: cache/train     # a cache built by betop_planner.training.cache.build_cache
  extra_cache_dirs: []       # more caches whose samples join cache_dir's (e.g. a recovery cache, data.build.recovery)
  allow_incomplete: false    # also train on a cache whose build has not finished (its written shards; the card says so)
  val_cache_dir: null        # separate validation cache; null splits val_fraction of the training shards off
  val_fraction: 0.1          # whole shards (= groups of scenarios) go to validation
  shuffle_window_shards: 4   # shards whose samples are mixed together in one epoch window
  shards_in_memory: 8        # decoded shards kept per dataset
  num_workers: 0             # DataLoader worker processes
  build:                     # `trainer` main: builds (or finishes) cache_dir first when suite or scenarios is set
    suite: null              # a named scenario suite (betop scenarios); null with scenarios null: cache must exist
    scenarios: null          # instead of a suite: "type:seeds,..." as in `betop simulate scenarios=...`
    sample_every: 10         # every k-th iteration of a scenario becomes a sample
    scenarios_per_shard: 16
    codec: deflate           # deflate (fast) | lzma (~40 % smaller shards, slower to write)
    workers: 2
    recovery: null           # DAgger-style: e.g. {planner: betop_network, checkpoint: shipped, challenge: cls_i}: each
                             # sample is the expert's recovery from where that planner's closed loop had ego
    nuplan:                  # nuPlan scenarios instead (needs the devkit; docs/nuplan_training.md)
      overrides: null        # devkit overrides, e.g. [scenario_builder=nuplan_mini, scenario_filter=all_scenarios]
      log: {}                # ScenarioLogConfig fields (betop_planner/nuplan/plugin/scenario_log.py)

augmentation:                # ego present-state perturbation (training samples only), see training/dataset.py
  enabled: false
  probability: 0.5
  max_longitudinal: 1.0      # [m]
  max_lateral: 0.5           # [m]
  max_heading: 0.15          # [rad]
  max_speed: 1.0             # [m/s]
  blend_steps: 20            # future steps over which ego's target rejoins the expert

spec: {}                     # FeatureSpec overrides for building the cache, e.g. `+spec.num_polylines=128`
model: {}                    # overrides of ModelConfig fields; add keys with a plus: `+model.d_model=64`
loss: {}                     # overrides of LossConfig fields, e.g. `+loss.topology_weight=10`

optimizer:
  lr: 1.0e-4
  weight_decay: 0.01
  betas: [0.9, 0.999]

scheduler:
  name: cosine               # cosine | step | constant (all after the linear warm-up)
  warmup_steps: 500          # linear warm-up from 0 over this many optimizer steps
  min_lr_ratio: 0.01         # cosine floor as a fraction of lr
  step_size: 10000           # step: multiply by gamma every step_size steps after warm-up
  gamma: 0.5

trainer:
  max_epochs: 20
  batch_size: 32             # per device (rank)
  grad_clip: 5.0             # gradient norm clip; null disables
  accelerator: cpu
  devices: 1                 # devices per node; with strategy=ddp one process each
  strategy: auto             # auto | ddp (data-parallel: each rank its part of every global batch, docs/nuplan_training.md)
  num_nodes: 1               # nodes of a multi-node ddp run (the global batch is batch_size x devices x num_nodes)
  precision: 32-true
  num_threads: null          # torch.set_num_threads; null leaves torch's default
  deterministic: true
  log_every_n_steps: 10
  limit_train_batches: null  # int (batches) or float (fraction); null = all
  limit_val_batches: null
  max_time: null             # "DD:HH:MM:SS" wall-clock limit (a bounded device run); null: none
  every_n_train_steps: 200   # also write lightning/last.ckpt every n steps (long CPU runs)

metrics:
  miss_threshold: 2.0        # [m] at the FDE step
  fde_step: -1               # index of the evaluation step (-1 = last = 8 s)

closed_loop_val:             # the BeTop planner drives val scenarios with the weights in training (built-in simulator)
  scenarios: null            # e.g. "all:200" (11 val scenarios); null disables; best -> output_dir/best_closed_loop.pt
  every_n_train_steps: 400
  challenge: cls_nr
  keep_all: false            # also keep every evaluated checkpoint (closed_loop/step_<N>.pt) to choose on more val scenarios later
  planner: betop             # the BeTop preset that drives: betop | betop_network (the network's own plans only)

checkpoint:
  monitor: val/ego_minADE    # the exported best.pt minimises (or maximises) this
  mode: min
  name: best.pt

logging:
  tensorboard: false         # also log to TensorBoard when the package is installed
