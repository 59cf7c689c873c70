"""Data-parallel training: each rank its part of every global batch, one writer, exact equivalence.

The two-process runs are real: Lightning's ddp strategy on CPU (gloo), launched from a script in a
subprocess, as `betop train trainer.devices=2 trainer.strategy=ddp trainer.accelerator=cpu` does."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from training_fixtures import TINY_CONFIG, FakeBuilder, fake_log_factory, tiny_extractor, tiny_factory

from betop_planner.app.compose import compose
from betop_planner.model.checkpoint import load_checkpoint, model_card_path
from betop_planner.training.cache import CacheConfig, build_cache
from betop_planner.training.dataset import ShardGroupedSampler, stack_collate
from betop_planner.training.trainer import TrainingComponents, fit

# Every rank runs this script (Lightning re-launches it with LOCAL_RANK set). It records the
# samples each rank trains on (ego_pose holds the sample's seed and iteration) and, on rank 0, the
# first step's gradients after DDP has averaged them.
_SCRIPT = """
import json, os, sys
sys.path.insert(0, {tests!r})
import torch
from lightning.pytorch.callbacks import Callback
from training_fixtures import TINY_CONFIG, tiny_extractor, tiny_factory
from betop_planner.app.compose import compose
from betop_planner.training.dataset import stack_collate
from betop_planner.training.trainer import TrainingComponents, fit
from test_ddp import sample_mean_loss

out = {out!r}

class Record(Callback):
    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
        seen = [[int(a), int(b)] for a, b in batch["ego_pose"][:, :2].tolist()]
        with open(os.path.join(out, f"seen_rank{{trainer.global_rank}}_epoch{{trainer.current_epoch}}.jsonl"), "a") as f:
            f.write(json.dumps(seen) + "\\n")

    def on_before_optimizer_step(self, trainer, pl_module, optimizer):
        if trainer.global_step == 0 and trainer.is_global_zero:
            torch.save({{k: p.grad.clone() for k, p in pl_module.model.named_parameters()}}, os.path.join(out, "grads_step0.pt"))

components = TrainingComponents(tiny_factory, dict(TINY_CONFIG), sample_mean_loss, tiny_extractor, stack_collate)
fit(compose("training/default", {overrides!r}), components, callbacks=[Record()])
"""


def sample_mean_loss(outputs, batch):
    """Each sample weighs 1/B: the mean over a global batch equals the mean of its ranks' means."""
    target = batch["agent_future"][..., :2].float()  # [B, A, T, 2]
    mask = batch["agent_future_mask"].float()  # [B, A, T]
    dist = (outputs["traj"] - target[:, :, None]).norm(dim=-1)  # [B, A, M, T]
    ade = (dist * mask[:, :, None]).sum(-1) / mask[:, :, None].sum(-1).clamp(min=1.0)  # [B, A, M]
    valid = batch["agent_mask"].float()  # [B, A]
    imitation = ((ade.min(-1).values * valid).sum(-1) / valid.sum(-1).clamp(min=1.0)).mean()  # mean of [B]
    pair = valid[:, :, None] * valid[:, None, :]  # [B, A, A]
    bce = torch.nn.functional.binary_cross_entropy_with_logits(outputs["topo"], batch["topo_agent"].float(), reduction="none")
    topology = ((bce * pair).sum((1, 2)) / pair.sum((1, 2)).clamp(min=1.0)).mean()
    return {"imitation": imitation, "topology": topology, "total": imitation + 0.1 * topology}


@pytest.fixture(scope="module")
def cache(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("ddp_cache")
    build_cache(root, [("cut_in", s) for s in range(9)], fake_log_factory, FakeBuilder(), CacheConfig(sample_every=3, scenarios_per_shard=2))
    return root  # 5 shards, 90 samples


def _overrides(cache: Path, out: Path, *extra: str) -> list:
    return [
        f"data.cache_dir={cache}",
        f"output_dir={out}",
        "data.val_fraction=0.2",
        "trainer.max_epochs=2",
        "trainer.every_n_train_steps=null",
        "scheduler.warmup_steps=3",
        "optimizer.lr=3e-3",
        "command=pytest",
        "trainer.num_threads=1",
        "resume=null",
        *extra,
    ]


def _run_two_ranks(cache: Path, out: Path, *extra: str) -> subprocess.CompletedProcess:
    out.mkdir(parents=True, exist_ok=True)
    overrides = _overrides(cache, out, "trainer.devices=2", "trainer.strategy=ddp", "trainer.accelerator=cpu", *extra)
    script = out / "train_ddp.py"
    script.write_text(_SCRIPT.format(tests=str(Path(__file__).parent), out=str(out), overrides=overrides))
    return subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=300, cwd=str(out))


def _seen(out: Path, rank: int, epoch: int) -> list:
    path = out / f"seen_rank{rank}_epoch{epoch}.jsonl"
    return [tuple(s) for line in path.read_text().splitlines() for s in json.loads(line)]


def test_rank_parts_cut_every_global_batch_and_cover_the_epoch_once():
    """Rank r takes the r-th slice of each global batch; the short tail is split; lengths agree."""
    sizes = [7, 5, 9, 5]  # 26 samples
    single = ShardGroupedSampler(sizes, seed=3, with_epoch=False)
    order = list(single)
    for world, b in [(2, 4), (3, 2), (2, 12), (4, 7)]:
        parts = []
        for rank in range(world):
            sampler = ShardGroupedSampler(sizes, seed=3, with_epoch=False)
            sampler.shard(rank, world, b)
            parts.append(list(sampler))
            assert len(sampler) == len(parts[-1])
        steps = [-(-len(p) // b) for p in parts]
        assert len(set(steps)) == 1, (world, b, steps)  # every rank takes the same number of steps
        visited = [i for p in parts for i in p]
        tail = 26 % (world * b)
        assert set(visited) == set(order)
        # exactly once, but for a tail with fewer samples than ranks (3 ranks, 2 left: one repeat)
        assert len(visited) == 26 + (world - tail if 0 < tail < world else 0), (world, b)
        # each global batch is the single-process batch of world x b samples
        g = world * b
        for step in range(26 // g):
            assert [i for p in parts for i in p[step * b : (step + 1) * b]] == order[step * g : (step + 1) * g]
    with pytest.raises(ValueError, match="rank"):
        single.shard(2, 2, 4)


def test_two_cpu_ranks_train_each_sample_once_and_write_one_checkpoint(cache, tmp_path):
    """trainer.devices=2 trainer.strategy=ddp on CPU: both ranks train, their epochs cover every
    training sample exactly once, rank 0 alone writes best.pt and its card, and the card records
    the world size and the global batch."""
    out = tmp_path / "ddp"
    done = _run_two_ranks(cache, out, "trainer.batch_size=4")
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.count("best checkpoint") == 0  # fit() itself prints nothing; the CLI prints once
    single = tmp_path / "single"
    fit(compose("training/default", _overrides(cache, single, "trainer.batch_size=8", "trainer.max_epochs=1")), _components())
    from betop_planner.training.cache import CacheReader
    from betop_planner.training.dataset import split_shards

    reader = CacheReader(cache)
    train_shards, _ = split_shards(reader.num_shards, 0.2, 0)
    expected = sorted(
        (int(s.split("/")[1]), int(i))
        for shard in train_shards
        for s, i in zip(reader.load_shard(shard).scenario_ids, reader.load_shard(shard).iterations)
    )
    for epoch in (0, 1):
        rank0, rank1 = _seen(out, 0, epoch), _seen(out, 1, epoch)
        assert rank0 and rank1 and not set(rank0) & set(rank1)
        assert sorted(rank0 + rank1) == expected
    assert sorted(p.name for p in out.glob("*.pt") if p.name != "grads_step0.pt") == ["best.pt"] and model_card_path(out / "best.pt").is_file()
    training = load_checkpoint(out / "best.pt", tiny_factory).training
    assert training["world_size"] == 2 and training["global_batch"] == 8
    assert "| world_size | 2 |" in model_card_path(out / "best.pt").read_text()


def _components() -> TrainingComponents:
    return TrainingComponents(tiny_factory, dict(TINY_CONFIG), sample_mean_loss, tiny_extractor, stack_collate)


def test_two_ranks_of_half_the_batch_give_the_first_step_gradients_of_one_process(cache, tmp_path):
    """devices=2 with per-device batch 4 against devices=1 with batch 8, the same seed: the first
    step's averaged gradients agree within float tolerance (the ranks split the same global batch)."""
    out = tmp_path / "ddp"
    done = _run_two_ranks(cache, out, "trainer.batch_size=4", "trainer.max_epochs=1", "trainer.limit_train_batches=1", "data.val_fraction=0.0")
    assert done.returncode == 0, done.stderr[-3000:]
    ddp = torch.load(out / "grads_step0.pt", weights_only=True)
    grads = _first_step_gradients(cache, tmp_path / "single", batch_size=8)
    assert sorted(grads) == sorted(ddp)
    for k in grads:
        torch.testing.assert_close(ddp[k], grads[k], rtol=1e-5, atol=1e-6)
    # the check can fail: another global batch (half of it) gives other gradients
    other = _first_step_gradients(cache, tmp_path / "single4", batch_size=4)
    assert any(not torch.allclose(other[k], grads[k], rtol=1e-5, atol=1e-6) for k in grads)
    np.testing.assert_equal(len(grads), len(other))


def _first_step_gradients(cache: Path, out: Path, batch_size: int) -> dict:
    """:return: parameter name -> gradient of one process's first optimiser step."""
    from lightning.pytorch.callbacks import Callback

    grads: dict = {}

    class Grab(Callback):
        def on_before_optimizer_step(self, trainer, pl_module, optimizer):
            if trainer.global_step == 0:
                grads.update({k: p.grad.clone() for k, p in pl_module.model.named_parameters()})

    extra = (f"trainer.batch_size={batch_size}", "trainer.max_epochs=1", "trainer.limit_train_batches=1", "data.val_fraction=0.0")
    fit(compose("training/default", _overrides(cache, out, *extra)), _components(), callbacks=[Grab()])
    return grads
