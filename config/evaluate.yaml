# `betop evaluate [overrides]`: open-loop metrics of a checkpoint on a synthetic suite, beside the
# constant-velocity baseline: ego minADE / minFDE / miss rate (best of the 36 plans and the top-1
# plan), agent minADE / minFDE, topology accuracy / AUC.
# E.g. `betop evaluate suite=test card=true` evaluates the shipped model and records it in its card.
checkpoint: shipped        # a checkpoint file, or "shipped" (the model inside the package)
suite: test                # a named suite, ignored when `scenarios` is set
scenarios: null
sample_every: 10           # every k-th iteration of each scenario is a sample
scenarios_per_shard: 16
workers: 2                 # cache-building processes
batch_size: 32
num_threads: null          # torch CPU threads; null leaves torch's default
fde_step: -1               # -1 = 8 s
miss_threshold: 2.0        # [m]
cache_dir: cache/eval/${suite}   # built on first use (resumable), reused afterwards
card: false                # true: write the metrics into the checkpoint's model card
