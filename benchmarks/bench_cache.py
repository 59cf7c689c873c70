"""Benchmark of the training data path: cache build rate, read rate, disk use vs one .npz per
sample, and training throughput (CPU, batch 32) of BeTopNet fed from the cache.

Usage::

    python benchmarks/bench_cache.py --scenarios 10 --sample-every 1 --workers 2 --steps 3

With ``--sample-every 1`` each scenario gives 150 samples, so 10 scenarios give 1,500; the
numbers for 10,000 samples are extrapolated linearly (the cache's cost per sample does not
depend on the cache size: shards are independent and the manifest is one small JSON file).
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path
from typing import Dict, List

import numpy as np
import torch

from betop_planner.app import wiring
from betop_planner.features.spec import FeatureSpec
from betop_planner.scenarios.catalog import SCENARIO_TYPES
from betop_planner.training import components as training_components
from betop_planner.training.cache import CacheConfig, CacheReader, build_cache
from betop_planner.training.dataset import ShardedDataset, ShardGroupedSampler

TARGET_SAMPLES = 10_000
BATCH_SIZE = 32


def _disk(paths: List[Path]) -> Dict[str, int]:
    """:param paths: files. :return: apparent bytes and allocated bytes (filesystem blocks)."""
    stats = [p.stat() for p in paths]
    return {"files": len(paths), "bytes": sum(s.st_size for s in stats), "allocated": sum(s.st_blocks * 512 for s in stats)}


def _mib(n: float) -> str:
    return f"{n / 2**20:8.1f} MiB"


def main() -> None:
    """Run the benchmark and print a report."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenarios", type=int, default=10)
    parser.add_argument("--sample-every", type=int, default=1)
    parser.add_argument("--scenarios-per-shard", type=int, default=2)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--codec", choices=("deflate", "lzma"), default="deflate")
    parser.add_argument("--steps", type=int, default=3, help="training steps timed (after one warm-up step)")
    parser.add_argument("--model", choices=("paper", "small"), default="paper", help="paper: ModelConfig defaults; small: D=64, 2+2 layers")
    parser.add_argument("--out", type=Path, default=None, help="work directory (default: a temp dir, removed)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    work = args.out or Path(tempfile.mkdtemp(prefix="bench_cache_"))
    work.mkdir(parents=True, exist_ok=True)
    spec = FeatureSpec()
    scenarios = [(SCENARIO_TYPES[i % len(SCENARIO_TYPES)], i) for i in range(args.scenarios)]
    cache_dir = work / "cache"
    shutil.rmtree(cache_dir, ignore_errors=True)

    # 1. cache build (generation + feature building + encoding), parallel over shards
    config = CacheConfig(sample_every=args.sample_every, scenarios_per_shard=args.scenarios_per_shard, codec=args.codec, builder_id=wiring.BUILDER_ID)
    t0 = time.perf_counter()
    manifest = build_cache(cache_dir, scenarios, wiring.log_factory, wiring.sample_builder(spec), config, spec, workers=args.workers)
    build_s = time.perf_counter() - t0
    n = int(manifest["num_samples"])
    print(
        f"cache build: {n} samples ({manifest['num_failed']} failed) from {len(scenarios)} scenarios "
        f"in {build_s:.1f} s with {args.workers} workers, {args.codec} -> {n / build_s:.1f} samples/s"
    )

    # 2. read rate (sha256 check + decode + pad), shard-grouped shuffled order
    reader = CacheReader(cache_dir)
    dataset = ShardedDataset(reader, max_shards_in_memory=4)
    order = ShardGroupedSampler(dataset.shard_sizes, seed=0, window_shards=4, with_epoch=False).order(0)
    t0 = time.perf_counter()
    samples = [dataset[int(i)] for i in order]
    read_s = time.perf_counter() - t0
    print(f"cache read: {n / read_s:.0f} samples/s (verify + decode + pad, shuffled within 4-shard windows)")

    # 3. disk use vs one compressed .npz per sample (same samples)
    shard_files = [cache_dir / str(e["file"]) for e in manifest["shards"]] + [cache_dir / "manifest.json"]
    sharded = _disk(shard_files)
    per_sample_dir = work / "per_sample"
    shutil.rmtree(per_sample_dir, ignore_errors=True)
    per_sample_dir.mkdir()
    t0 = time.perf_counter()
    for i, s in enumerate(samples):
        np.savez_compressed(per_sample_dir / f"{i:06d}.npz", **s)
    per_sample_s = time.perf_counter() - t0
    single = _disk(sorted(per_sample_dir.iterdir()))
    scale = TARGET_SAMPLES / n
    print("disk use                       measured ({:d} samples)       extrapolated to {:d}".format(n, TARGET_SAMPLES))
    for name, d in (("sharded cache", sharded), ("one .npz per sample", single)):
        print(
            f"  {name:22s} {d['files']:6d} files {_mib(d['bytes'])} ({_mib(d['allocated'])} allocated)"
            f"   {int(np.ceil(d['files'] * scale))} files {_mib(d['bytes'] * scale)}"
        )
    print(
        f"  ratio sharded / per-sample: {sharded['bytes'] / single['bytes']:.2f} (bytes), "
        f"{sharded['allocated'] / single['allocated']:.2f} (allocated); per-sample write {n / per_sample_s:.0f} samples/s"
    )

    # 4. training throughput, batch 32, from the cache through the real collate
    overrides = {} if args.model == "paper" else {"d_model": 64, "num_encoder_layers": 2, "num_decoder_layers": 2, "ffn_dim": 256}
    components = training_components.betop_components({"model": overrides})
    model = components.model_factory(components.model_config)
    model.train()
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-4, weight_decay=0.01)
    batches = [components.collate([samples[int(j) % n] for j in range(k * BATCH_SIZE, (k + 1) * BATCH_SIZE)]) for k in range(args.steps + 1)]
    times = []
    for k, batch in enumerate(batches):
        t0 = time.perf_counter()
        loss = components.loss_fn(model(batch), batch)["total"]
        optimizer.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 5.0)
        optimizer.step()
        if k:  # step 0 is a warm-up
            times.append(time.perf_counter() - t0)
    step_s = float(np.mean(times))
    polylines = int(batches[0]["map_points"].shape[1])
    print(
        f"training ({args.model} model, {sum(p.numel() for p in model.parameters()):,} params, 1 thread, "
        f"batch {BATCH_SIZE}, {polylines} polylines after trimming): {step_s:.2f} s/step -> "
        f"{BATCH_SIZE / step_s:.1f} samples/s (mean of {len(times)} steps)"
    )
    print(f"machine: {os.cpu_count()} CPUs, torch {torch.__version__}")
    if args.out is None:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
