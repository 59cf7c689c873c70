"""A/B of trained BeTopNet checkpoints: does the plan scorer learn, and does every loss term pull?

Usage: python benchmarks/mechanisms_ab.py --cache <val cache> --run a=<ckpt>
       --run b=<ckpt> [--run ...] [--share-batches 4] [--threads 1]

For each ``label=checkpoint[:loss]`` (loss: ``default`` = today's LossConfig, the only one since
the loss of the checkpoints before 0.5.0 was retired in 0.10.0; it is at commit 6098569) it
prints, over the whole cache:
the ego plan classification loss (cross-entropy of the best of the M x M_J plans, ln 36 = 3.58
for uniform scores), ego minADE / top-1 ADE and their ratio, ego top-1-trunk minADE, agent
minADE, topology AUC (on the authors' pairs: movers' rows), and each weighted loss term's share
of the gradient norm on the planning heads and on the shared encoder (mean over the first
``--share-batches`` batches, each checkpoint under the named training loss, dropout off).
Every checkpoint is read with the same code and the same cache, so the labels are today's.
Results also go to ``--out`` as JSON.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path
from typing import Dict, List

import numpy as np
import torch
from torch.utils.data import DataLoader

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from betop_planner.features.spec import FEATURE_SPEC_VERSION  # noqa: E402
from betop_planner.model.checkpoint import load_checkpoint  # noqa: E402
from betop_planner.training.cache import CacheReader  # noqa: E402
from betop_planner.training.components import betop_components  # noqa: E402
from betop_planner.training.dataset import ShardedDataset, ShardGroupedSampler  # noqa: E402
from betop_planner.training.grad_shares import gradient_shares, weighted_terms  # noqa: E402
from betop_planner.training.losses import LossConfig, betop_loss  # noqa: E402
from betop_planner.training.metrics import MetricAccumulator  # noqa: E402

LOSSES = {"default": LossConfig()}
COLUMNS = (
    ("ego_cls", "ego plan cls loss"),
    ("ego_minADE", "ego minADE"),
    ("ego_top1_ADE", "ego top-1 ADE"),
    ("top1_over_min", "top-1 / minADE"),
    ("ego_top1_trunk_minADE", "top-1 trunk minADE"),
    ("agent_minADE", "agent minADE"),
    ("topo_auc", "topology AUC"),
    ("planning/imitation", "plan grad: imitation"),
    ("planning/contingency", "plan grad: contingency"),
    ("encoder/imitation", "enc grad: imitation"),
    ("encoder/topology", "enc grad: topology"),
    ("encoder/contingency", "enc grad: contingency"),
)


def measure(checkpoint: Path, cache: Path, loss: LossConfig, share_batches: int, batch_size: int) -> Dict[str, float]:
    """:return: open-loop metrics, the ego cls loss and the gradient shares of one checkpoint."""
    components = betop_components({})
    loaded = load_checkpoint(checkpoint, components.model_factory, FEATURE_SPEC_VERSION)
    model = loaded.model
    # the loss sizes come from the model (t_b, K_M), the weights and reductions from ``loss``
    loss = dataclasses.replace(loss, num_interactive=model.config.num_interactive)
    reader = CacheReader(cache, FEATURE_SPEC_VERSION)
    dataset = ShardedDataset(reader, None)
    sampler = ShardGroupedSampler(dataset.shard_sizes, shuffle=False, with_epoch=False)
    loader = DataLoader(dataset, batch_size, sampler=sampler, collate_fn=components.collate)
    acc = MetricAccumulator()
    cls_sum, cls_n = 0.0, 0
    shares: List[Dict[str, float]] = []
    for i, batch in enumerate(loader):
        n = int(batch["agent_mask"].shape[0])
        if i < share_batches:
            model.train()
            for m in model.modules():  # dropout off: the shares of the weights, not of a mask draw
                if isinstance(m, torch.nn.Dropout):
                    m.eval()
            losses = betop_loss(model(batch), batch, loss)
            terms = weighted_terms(losses, loss.topology_weight, loss.contingency_weight)
            shares.append(gradient_shares(model, terms).shares)
            model.zero_grad(set_to_none=True)
        model.eval()
        with torch.no_grad():
            out = model(batch)
            acc.update(components.extractor(out, batch))
            cls_sum += float(betop_loss(out, batch, loss)["ego_cls"]) * n
            cls_n += n
    metrics = {k: float(v) for k, v in acc.compute().items()}
    metrics["ego_cls"] = cls_sum / max(cls_n, 1)
    metrics["top1_over_min"] = metrics["ego_top1_ADE"] / metrics["ego_minADE"]
    for key in shares[0] if shares else ():
        metrics[key] = float(np.mean([s[key] for s in shares]))
    return metrics


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cache", type=Path, required=True, help="validation cache (labels of today's code)")
    parser.add_argument("--run", action="append", required=True, help="label=checkpoint[:default]")
    parser.add_argument("--share-batches", type=int, default=4)
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    results: Dict[str, Dict[str, float]] = {}
    for spec in args.run:
        label, _, rest = spec.partition("=")
        path, _, loss_name = rest.partition(":")
        loss_name = loss_name or "default"
        if loss_name not in LOSSES:
            parser.error(f"--run {spec}: loss must be one of {sorted(LOSSES)}")
        torch.manual_seed(0)
        results[label] = measure(Path(path), args.cache, LOSSES[loss_name], args.share_batches, args.batch_size)
    print("| run | " + " | ".join(title for _, title in COLUMNS) + " |")
    print("|---" * (len(COLUMNS) + 1) + "|")
    for label, m in results.items():
        print(f"| {label} | " + " | ".join(f"{m.get(key, float('nan')):.3f}" for key, _ in COLUMNS) + " |")
    if args.out:
        args.out.write_text(json.dumps(results, indent=1, sort_keys=True))


if __name__ == "__main__":
    main()
