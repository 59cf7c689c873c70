"""Training loop: a Lightning module around a model + loss, the fit / evaluate entry points.

``fit(cfg)`` takes the composed ``config/training/default.yaml`` (Hydra overrides from the command
line: ``python -m betop_planner.app.train trainer.max_epochs=5 optimizer.lr=3e-4``) and
returns the exported best checkpoint (our format, :mod:`betop_planner.model.checkpoint`) with
its model card. Lightning's own ``lightning/last.ckpt`` (optimizer, scheduler, loop state) is
only the resume state. Everything model-specific comes in through :class:`TrainingComponents`
(model factory, loss, collate, output -> metric adapter), so the loop is tested with stand-ins
and wired to BeTopNet in :mod:`betop_planner.training.components`.

Determinism: ``lightning.seed_everything(seed)``, ``Trainer(deterministic=True)`` and a data
order drawn from ``(seed, epoch)`` (:class:`ShardGroupedSampler`, whose ``set_epoch`` Lightning
calls). A resume from an epoch boundary replays the same order; a resume from a mid-epoch
step checkpoint restarts that epoch's order from its beginning (Lightning does not fast-forward
a map-style loader).
"""

from __future__ import annotations

import logging
import math
import os
import pickle
import platform
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence, Union, cast

import lightning as L
import numpy as np
import torch
from lightning.pytorch.callbacks import Callback, ModelCheckpoint
from lightning.pytorch.core.optimizer import LightningOptimizer
from lightning.pytorch.loggers import CSVLogger
from lightning.pytorch.utilities.types import OptimizerLRSchedulerConfig
from omegaconf import DictConfig, OmegaConf
from torch import Tensor, nn
from torch.utils.data import DataLoader

from betop_planner.common.overrides import coerce_value
from betop_planner.features.spec import FEATURE_SPEC_VERSION
from betop_planner.model.checkpoint import describe_mismatch, load_checkpoint, save_checkpoint, write_model_card
from betop_planner.training.cache import CacheReader, CacheUnion
from betop_planner.training.closed_loop_val import ClosedLoopValidation, closed_loop_val_config
from betop_planner.training.dataset import ShardedDataset, ShardGroupedSampler, StatePerturbation, split_shards
from betop_planner.training.grad_shares import card_fields
from betop_planner.training.metrics import MetricAccumulator, PredictionBatch

logger = logging.getLogger(__name__)

LossFn = Callable[[Any, Dict[str, Tensor]], Dict[str, Tensor]]
Extractor = Callable[[Any, Dict[str, Tensor]], PredictionBatch]
Collate = Callable[[Sequence[Dict[str, np.ndarray]]], Dict[str, Tensor]]
ModelFactory = Callable[[Dict[str, object]], nn.Module]

TOTAL_KEY = "total"
RESUME_DIR = "lightning"
EGO_SLOT = 0  # agent slot of ego in every sample (features/spec.py)
EGO_VELOCITY = slice(4, 6)  # vx, vy columns of agent_history (features/spec.py)
LAST_CKPT = "last.ckpt"


class TrainingConfigError(ValueError):
    """A training config value is impossible; the message names the key."""


@dataclass(frozen=True)
class TrainingComponents:
    """The model-specific pieces the loop is given.

    :param model_factory: model config dict -> a fresh model.
    :param model_config: the config dict of the model to train (stored in checkpoints).
    :param loss_fn: (outputs, batch) -> named scalar losses with a ``total`` entry.
    :param extractor: (outputs, batch) -> what the metrics need (numpy).
    :param collate: list of sample dicts -> batch of tensors.
    :param grad_terms: losses -> the weighted terms whose gradient shares are recorded at the
        first step and at the end of every epoch (:mod:`~betop_planner.training.grad_shares`);
        None records none.
    :param loss_summary: loss settings recorded in the checkpoint's training facts.
    """

    model_factory: ModelFactory
    model_config: Dict[str, object]
    loss_fn: LossFn
    extractor: Extractor
    collate: Collate
    grad_terms: Optional[Callable[[Dict[str, Tensor]], Dict[str, Tensor]]] = None
    loss_summary: Optional[Dict[str, object]] = None


@dataclass(frozen=True)
class OptimConfig:
    """AdamW and its learning-rate schedule.

    :param lr: peak learning rate.
    :param weight_decay: AdamW decoupled weight decay.
    :param betas: AdamW betas.
    :param scheduler: ``cosine``, ``step`` or ``constant`` after the warm-up.
    :param warmup_steps: optimizer steps of linear warm-up from 0 to ``lr``.
    :param min_lr_ratio: cosine floor as a fraction of ``lr``.
    :param step_size: ``step``: steps between decays.
    :param gamma: ``step``: decay factor.
    """

    lr: float = 1e-4
    weight_decay: float = 0.01
    betas: tuple = (0.9, 0.999)
    scheduler: str = "cosine"
    warmup_steps: int = 500
    min_lr_ratio: float = 0.01
    step_size: int = 10000
    gamma: float = 0.5

    def __post_init__(self) -> None:
        if not self.lr > 0:
            raise TrainingConfigError(f"optimizer.lr must be > 0, got {self.lr}")
        if self.scheduler not in ("cosine", "step", "constant"):
            raise TrainingConfigError(f"scheduler.name must be cosine, step or constant, got '{self.scheduler}'")
        if self.warmup_steps < 0:
            raise TrainingConfigError(f"scheduler.warmup_steps must be >= 0, got {self.warmup_steps}")
        if not 0.0 <= self.min_lr_ratio <= 1.0:
            raise TrainingConfigError(f"scheduler.min_lr_ratio must lie in [0, 1], got {self.min_lr_ratio}")
        if self.step_size < 1:
            raise TrainingConfigError(f"scheduler.step_size must be >= 1, got {self.step_size}")


def lr_factor(step: int, total_steps: int, cfg: OptimConfig) -> float:
    """Learning-rate multiplier at an optimizer step: linear warm-up, then the chosen decay.

    :param step: optimizer steps taken so far.
    :param total_steps: steps of the whole run (the cosine reaches its floor there).
    :param cfg: schedule settings.
    :return: factor applied to ``cfg.lr``.
    """
    if cfg.warmup_steps > 0 and step < cfg.warmup_steps:
        return (step + 1) / cfg.warmup_steps
    after = step - cfg.warmup_steps
    if cfg.scheduler == "constant":
        return 1.0
    if cfg.scheduler == "step":
        return cfg.gamma ** (after // cfg.step_size)
    span = max(1, total_steps - cfg.warmup_steps)
    progress = min(1.0, after / span)
    return cfg.min_lr_ratio + (1.0 - cfg.min_lr_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))


def _to_numpy(x: Any) -> Any:
    return x.detach().cpu().numpy() if isinstance(x, Tensor) else x


class PlanningModule(L.LightningModule):
    """Lightning wrapper: forward, loss, AdamW + schedule, validation metrics.

    :param model: the network.
    :param loss_fn: (outputs, batch) -> losses with ``total``.
    :param extractor: (outputs, batch) -> :class:`PredictionBatch`.
    :param optim: optimizer / schedule settings.
    :param fde_step: FDE / miss evaluation step.
    :param miss_threshold: [m] miss distance.
    """

    def __init__(
        self,
        model: nn.Module,
        loss_fn: LossFn,
        extractor: Extractor,
        optim: OptimConfig = OptimConfig(),
        fde_step: int = -1,
        miss_threshold: float = 2.0,
        grad_terms: Optional[Callable[[Dict[str, Tensor]], Dict[str, Tensor]]] = None,
    ) -> None:
        super().__init__()
        self.model = model
        self.loss_fn = loss_fn
        self.extractor = extractor
        self.optim = optim
        self.grad_terms = grad_terms
        self.val_metrics = MetricAccumulator(fde_step, miss_threshold)
        self.last_val_metrics: Dict[str, float] = {}
        self.last_val_step = -1  # global step whose weights last_val_metrics describe
        # gradient shares: at the first step ("step0") and at the last batch of the latest epoch ("end")
        self.grad_shares: Dict[str, Dict[str, float]] = {}

    def forward(self, batch: Dict[str, Tensor]) -> Any:
        """:param batch: feature batch. :return: model outputs."""
        return self.model(batch)

    @staticmethod
    def _batch_size(batch: Dict[str, Tensor]) -> int:
        return int(next(iter(batch.values())).shape[0])

    def _losses(self, batch: Dict[str, Tensor]):
        outputs = self.model(batch)
        losses = self.loss_fn(outputs, batch)
        if TOTAL_KEY not in losses:
            raise KeyError(f"loss function returned {sorted(losses)}; it must include '{TOTAL_KEY}'")
        return outputs, losses

    def training_step(self, batch: Dict[str, Tensor], batch_idx: int) -> Tensor:
        """:param batch: feature batch. :param batch_idx: index. :return: total loss."""
        _, losses = self._losses(batch)
        n = self._batch_size(batch)
        self._record_grad_shares(losses, batch_idx)
        self.log_dict({f"train/{k}": v.detach() for k, v in losses.items()}, batch_size=n, on_step=True, on_epoch=True, sync_dist=True)
        # cast: configure_optimizers gives one optimizer
        self.log("train/lr", cast(LightningOptimizer, self.optimizers()).param_groups[0]["lr"], batch_size=n, on_step=True, on_epoch=False)
        return losses[TOTAL_KEY]

    def _record_grad_shares(self, losses: Dict[str, Tensor], batch_idx: int) -> None:
        """Each weighted term's gradient share at the first step and on each epoch's last batch."""
        if self.grad_terms is None:
            return
        last = self.trainer is not None and batch_idx == int(self.trainer.num_training_batches) - 1
        first = self.global_step == 0
        if not (first or last):
            return
        from betop_planner.training.grad_shares import gradient_shares

        shares = gradient_shares(self.model, self.grad_terms(losses))
        step = {"step": float(self.global_step), **shares.shares}
        if first:
            self.grad_shares["step0"] = step
        if last:
            self.grad_shares["end"] = step
        logger.info("gradient shares at step %d: %s", self.global_step, ", ".join(f"{k} {v:.3f}" for k, v in shares.shares.items()))
        # straight to the loggers, at this step only (self.log would repeat the value in every row)
        for sink in getattr(self, "loggers", None) or []:
            sink.log_metrics({f"train/grad_share/{k}": v for k, v in shares.shares.items()}, step=self.global_step)

    def on_validation_epoch_start(self) -> None:
        """Reset the metric sums."""
        self.val_metrics.reset()

    def validation_step(self, batch: Dict[str, Tensor], batch_idx: int) -> None:
        """:param batch: feature batch. :param batch_idx: index."""
        outputs, losses = self._losses(batch)
        n = self._batch_size(batch)
        self.log_dict({f"val/loss_{k}": v.detach() for k, v in losses.items()}, batch_size=n, on_epoch=True, sync_dist=True)
        self.val_metrics.update(self.extractor(outputs, batch))

    def on_validation_epoch_end(self) -> None:
        """Log exact epoch means of the validation metrics (over every rank's samples)."""
        trainer = self._trainer  # None outside a Trainer (the property would raise)
        if trainer is not None and trainer.world_size > 1:
            import torch.distributed as dist

            shares: List[Any] = [None] * trainer.world_size
            dist.all_gather_object(shares, self.val_metrics.state())
            merged = MetricAccumulator(self.val_metrics.fde_step, self.val_metrics.miss_threshold)
            for share in shares:
                merged.merge(share)
            self.val_metrics = merged
        metrics = self.val_metrics.compute()
        self.last_val_metrics = {f"val/{k}": float(v) for k, v in metrics.items()}
        self.last_val_step = int(self.global_step)
        finite = {k: v for k, v in self.last_val_metrics.items() if np.isfinite(v)}
        if finite:
            self.log_dict(finite, sync_dist=True)  # the same on every rank: the mean of equals

    def configure_optimizers(self) -> OptimizerLRSchedulerConfig:
        """:return: AdamW and a per-step LambdaLR."""
        cfg = self.optim
        optimizer = torch.optim.AdamW(self.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay, betas=tuple(cfg.betas))
        total = int(self.trainer.estimated_stepping_batches) if self.trainer is not None else 1
        scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: lr_factor(step, total, cfg))
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "step"}}


def hardware_summary() -> str:
    """:return: one line naming the machine the run used."""
    cuda = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "no GPU"
    return (
        f"{platform.machine()} {platform.processor() or platform.system()}, {os.cpu_count()} CPUs, "
        f"torch {torch.__version__} ({torch.get_num_threads()} threads), {cuda}"
    )


class DataPosition(Callback):
    """Where the training stands inside its epoch, and the random state, kept in the resume file.

    Lightning's resume state holds the weights, the optimiser and the loops' counters, but a run
    killed mid-epoch restarts the epoch's data from its first batch and draws new dropout masks:
    the resumed weights then drift from an uninterrupted run's. This callback stores the batches
    the current epoch has trained on and torch's random state; on resume the sampler skips those
    batches (:meth:`ShardGroupedSampler.resume_at`) and the random state is put back, so the run
    continues bit for bit (CPU; GPU kernels may still be non-deterministic).

    With several ranks it also gives each rank its part of the data (:meth:`ShardGroupedSampler.shard`).

    :param sampler: the training loader's sampler.
    :param batch_size: samples per training batch (per rank).
    :param val_sampler: the validation loader's sampler, sharded the same way.
    """

    def __init__(self, sampler: ShardGroupedSampler, batch_size: int, val_sampler: Optional[ShardGroupedSampler] = None) -> None:
        self.sampler, self.batch_size, self.val_sampler = sampler, int(batch_size), val_sampler
        self.epoch, self.batches = 0, 0

    def setup(self, trainer: L.Trainer, pl_module: L.LightningModule, stage: str) -> None:
        """The ranks are known here (after the launch, before the loaders are read): each takes its part."""
        for sampler in (self.sampler, self.val_sampler):
            if sampler is not None:
                sampler.shard(trainer.global_rank, trainer.world_size, self.batch_size)

    def on_train_epoch_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        """A new epoch (or the resumed one: its restored count stands until its first batch ends)."""
        if trainer.current_epoch != self.epoch:
            self.epoch, self.batches = trainer.current_epoch, 0

    def on_train_batch_end(self, trainer: L.Trainer, pl_module: L.LightningModule, outputs: Any, batch: Any, batch_idx: int) -> None:
        """Count the batch (before the resume checkpoint of this step is written: checkpoints run last)."""
        self.epoch, self.batches = trainer.current_epoch, batch_idx + 1

    def state_dict(self) -> Dict[str, Any]:
        """:return: the epoch, its trained batches and torch's random state (tensors and plain values only)."""
        state: Dict[str, Any] = {"epoch": self.epoch, "batches": self.batches, "torch_rng": torch.get_rng_state()}
        if torch.cuda.is_available() and torch.cuda.is_initialized():
            state["cuda_rng"] = torch.cuda.get_rng_state_all()
        return state

    def load_state_dict(self, state_dict: Dict[str, Any]) -> None:
        """:param state_dict: restored on resume; the next pass over that epoch skips its trained batches."""
        self.epoch, self.batches = int(state_dict["epoch"]), int(state_dict["batches"])
        self.sampler.resume_at(self.epoch, self.batches * self.batch_size)
        torch.set_rng_state(state_dict["torch_rng"])
        if "cuda_rng" in state_dict and torch.cuda.is_available():
            torch.cuda.set_rng_state_all(state_dict["cuda_rng"])


class BestCheckpointExporter(Callback):
    """Writes our checkpoint + model card whenever the monitored validation metric improves.

    :param path: the exported checkpoint file.
    :param model_config: stored in the checkpoint.
    :param data_summary: stored in the checkpoint.
    :param monitor: metric name (as logged, e.g. ``val/ego_minADE``).
    :param mode: ``min`` or ``max``.
    :param command: training command for the model card.
    """

    def __init__(
        self,
        path: Path,
        model_config: Mapping[str, object],
        data_summary: Mapping[str, object],
        monitor: str = "val/ego_minADE",
        mode: str = "min",
        command: str = "",
    ) -> None:
        if mode not in ("min", "max"):
            raise TrainingConfigError(f"checkpoint.mode must be min or max, got '{mode}'")
        self.path = Path(path)
        self.model_config = dict(model_config)
        self.data_summary = dict(data_summary)
        self.monitor = monitor
        self.mode = mode
        self.command = command
        self.best: Optional[float] = None
        self.elapsed_s = 0.0  # training time over all sessions of this run (restored on resume)
        self._session_start = time.time()
        self._session_base = 0.0
        self.loss_summary: Dict[str, object] = {}
        self.lineage: Dict[str, object] = {}  # set by fit() for a warm start (init_from)
        self._grad_shares: Dict[str, Dict[str, float]] = {}  # survives a resume (step0 is never recomputed)
        self.batch_size = 0  # per-rank batch, set by fit() (the card's global batch)

    def state_dict(self) -> Dict[str, Any]:
        """:return: the state Lightning stores in its checkpoint."""
        return {"best": self.best, "elapsed_s": self._elapsed(), "grad_shares": dict(self._grad_shares)}

    def load_state_dict(self, state_dict: Dict[str, Any]) -> None:
        """:param state_dict: restored on resume."""
        self.best = state_dict.get("best")
        self._session_base = float(state_dict.get("elapsed_s", 0.0))
        self._session_start = time.time()
        self._grad_shares = dict(state_dict.get("grad_shares", {}))

    def _elapsed(self) -> float:
        return self._session_base + (time.time() - self._session_start)

    def on_fit_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        """Start the clock of this process's part of the run."""
        self._session_start = time.time()

    def _improved(self, value: float) -> bool:
        if not np.isfinite(value):
            return False
        if self.best is None:
            return True
        return value < self.best if self.mode == "min" else value > self.best

    def export(self, trainer: L.Trainer, pl_module: PlanningModule, metrics: Mapping[str, float], epochs: int) -> Path:
        """Write the checkpoint and its card now.

        :param trainer: the trainer (step facts).
        :param pl_module: the module whose model is saved.
        :param metrics: validation metrics to record.
        :param epochs: epochs trained into these weights.
        :return: the checkpoint path.
        """
        if not getattr(trainer, "is_global_zero", True):  # one writer: rank 0 (every rank holds the same weights)
            return self.path
        training = {
            "command": self.command,
            "epochs": int(epochs),
            "global_step": int(trainer.global_step),
            "world_size": int(getattr(trainer, "world_size", 1)),
            "global_batch": int(self.batch_size) * int(getattr(trainer, "world_size", 1)) * int(getattr(trainer, "accumulate_grad_batches", 1)),
            "duration_s": round(self._elapsed(), 1),
            "hardware": hardware_summary(),
            "monitor": f"{self.monitor} ({self.mode})",
            "finished_utc": time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime()),
        }
        if self.loss_summary:
            training["loss"] = dict(self.loss_summary)
        training.update(self.lineage)
        self._grad_shares.update(getattr(pl_module, "grad_shares", {}) or {})
        training.update(card_fields(self._grad_shares))
        save_checkpoint(self.path, pl_module.model, self.model_config, self.data_summary, dict(metrics), training, FEATURE_SPEC_VERSION)
        write_model_card(self.path)
        return self.path

    def on_validation_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        """Export when the monitored metric improved."""
        pl_module = cast(PlanningModule, pl_module)  # cast: fit() gives this callback to a PlanningModule's trainer
        if trainer.sanity_checking:
            return
        metrics = dict(pl_module.last_val_metrics)
        value = metrics.get(self.monitor, float("nan"))
        if self._improved(value):
            self.best = float(value)
            self.export(trainer, pl_module, metrics, trainer.current_epoch + 1)  # validation ends an epoch

    def on_train_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        """Without any validation result, export the final weights so ``fit`` always returns a checkpoint."""
        pl_module = cast(PlanningModule, pl_module)  # cast: fit() gives this callback to a PlanningModule's trainer
        if not self.path.exists():
            self.export(trainer, pl_module, dict(pl_module.last_val_metrics), trainer.current_epoch)


def _plain(cfg: Union[DictConfig, Mapping[str, Any]]) -> Dict[str, Any]:
    # cast: a DictConfig's container is a dict
    return cast(Dict[str, Any], OmegaConf.to_container(cfg, resolve=True)) if isinstance(cfg, DictConfig) else dict(cfg)


def optim_config(cfg: Mapping[str, Any]) -> OptimConfig:
    """:param cfg: the training config (``optimizer`` and ``scheduler`` nodes). :return: the settings."""
    opt, sch = cfg["optimizer"], cfg["scheduler"]
    return OptimConfig(
        lr=float(opt["lr"]),
        weight_decay=float(opt["weight_decay"]),
        betas=tuple(float(b) for b in opt["betas"]),
        scheduler=str(sch["name"]),
        warmup_steps=int(sch["warmup_steps"]),
        min_lr_ratio=float(sch["min_lr_ratio"]),
        step_size=int(sch["step_size"]),
        gamma=float(sch["gamma"]),
    )


def perturbation_from_config(aug: Mapping[str, Any]) -> Optional[StatePerturbation]:
    """:param aug: the ``augmentation`` node. :return: the transform, or None when disabled."""
    if not aug.get("enabled", False):
        return None
    fields = {k: v for k, v in aug.items() if k != "enabled"}
    return StatePerturbation(**fields)


def make_loaders(cfg: Mapping[str, Any], collate: Collate):
    """Datasets and loaders for training and validation.

    :param cfg: the training config (``data``, ``augmentation``, ``trainer``, ``seed``).
    :param collate: batch collation.
    :return: (train loader, val loader or None, data summary dict).
    """
    data, seed = cfg["data"], int(cfg["seed"])
    incomplete = coerce_value(data.get("allow_incomplete", False), bool, "data.allow_incomplete")
    extra = data.get("extra_cache_dirs") or []
    if isinstance(extra, str):
        raise TrainingConfigError(f"data.extra_cache_dirs must be a list of cache folders, got the string {extra!r}")
    readers = [CacheReader(Path(str(d)), FEATURE_SPEC_VERSION, allow_incomplete=incomplete) for d in [data["cache_dir"], *extra]]
    reader: Union[CacheReader, CacheUnion] = readers[0] if len(readers) == 1 else CacheUnion(readers)
    batch_size = int(cfg["trainer"]["batch_size"])
    if batch_size < 1:
        raise TrainingConfigError(f"trainer.batch_size must be >= 1, got {batch_size}")
    summary: Dict[str, object] = {"train_" + k: v for k, v in reader.summary().items()}
    val_reader: Union[CacheReader, CacheUnion, None]
    if data.get("val_cache_dir"):
        val_reader = CacheReader(Path(data["val_cache_dir"]), FEATURE_SPEC_VERSION)
        train_shards: Optional[List[int]] = None
        val_shards: Optional[List[int]] = None
        summary.update({"val_" + k: v for k, v in val_reader.summary().items()})
    else:
        train_shards, val_shards = split_shards(reader.num_shards, float(data["val_fraction"]), seed)
        val_reader = reader if val_shards else None
        summary["val_shards"] = val_shards
    transform = perturbation_from_config(cfg.get("augmentation", {}))
    in_memory = int(data.get("shards_in_memory", 8))
    train_set = ShardedDataset(reader, train_shards, in_memory, transform, seed)
    summary["train_samples_used"] = len(train_set)
    sampler = ShardGroupedSampler(train_set.shard_sizes, seed, True, int(data.get("shuffle_window_shards", 4)), True)
    workers = int(data.get("num_workers", 0))
    # The loader's own generator: making an iterator must not draw from torch's global random state,
    # which a resumed run restores (DataPosition) and dropout reads.
    generator = torch.Generator().manual_seed(seed)
    train_loader = DataLoader(train_set, batch_size, sampler=sampler, collate_fn=collate, num_workers=workers, generator=generator)
    val_loader = None
    if val_reader is not None:
        val_set = ShardedDataset(val_reader, val_shards, in_memory)
        summary["val_samples_used"] = len(val_set)
        val_sampler = ShardGroupedSampler(val_set.shard_sizes, seed, False, with_epoch=False)
        val_loader = DataLoader(val_set, batch_size, sampler=val_sampler, collate_fn=collate, num_workers=workers)
    summary["augmentation"] = str(transform) if transform is not None else "off"
    return train_loader, val_loader, summary


def _resume_path(cfg: Mapping[str, Any], out: Path) -> Optional[str]:
    resume = cfg.get("resume")
    if resume is None or resume is False or str(resume).lower() in ("null", "none", "false"):
        return None
    if str(resume) == "auto":
        last = out / RESUME_DIR / LAST_CKPT
        return str(last) if last.exists() else None
    path = Path(str(resume))
    if not path.is_file():
        raise TrainingConfigError(f"resume: checkpoint {path} does not exist")
    return str(path)


RESUME_KEYS = ("state_dict", "optimizer_states", "loops", "global_step")


def read_resume_state(path: Path, module: nn.Module) -> None:
    """Check a resume file before Lightning reads it: one line naming the file for each way it can be bad.

    It is read as the checkpoints are, tensors and plain values only, so a file that carries code
    is refused rather than run; it must be a Lightning training state whose weights fit ``module``.

    :param path: the resume file (``lightning/last.ckpt`` or ``resume=<path>``).
    :param module: the LightningModule about to be resumed.
    :raises TrainingConfigError: truncated, foreign, code-carrying or mismatched files.
    """
    fresh = "delete it or pass resume=null to start afresh"
    try:
        state = torch.load(Path(path), map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:
        raise TrainingConfigError(
            f"resume: {path} holds objects other than tensors and plain values; it is refused (loading it could run code): {fresh}"
        ) from None
    except Exception as exc:  # noqa: BLE001 - a damaged file fails in many ways (EOF, zip, unpickler stack); all are one line
        reason = (str(exc).strip().splitlines() or [type(exc).__name__])[0][:120]
        raise TrainingConfigError(f"resume: {path} is not a readable training state (truncated or not a torch file: {reason}); {fresh}") from None
    missing = [k for k in RESUME_KEYS if not isinstance(state, dict) or k not in state]
    if missing:
        raise TrainingConfigError(f"resume: {path} is not a Lightning training state (it lacks {', '.join(missing)}); {fresh}")
    problems = describe_mismatch(module.state_dict(), state["state_dict"])
    if problems:
        raise TrainingConfigError(f"resume: {path} does not fit the model being trained: {'; '.join(problems)}; {fresh}")


def warm_start(model: nn.Module, model_config: Mapping[str, object], path: Path, model_factory: ModelFactory) -> Dict[str, object]:
    """Start training from a checkpoint's weights (``init_from``) instead of a fresh initialisation.

    The checkpoint is loaded strictly (its own file, card and config checks), then its tensors are
    copied into ``model``, which must have exactly the same names and shapes, except for modules
    the model names in ``warm_start_additions()``: those start at zero output and keep their own
    initialisation. The configs may differ
    in fields that change behaviour but not parameters (``topo_top_k``, ``relation_per_mode``, ...):
    those differences are recorded, as is the parent's own lineage, so a model card names every
    run its weights passed through.

    :param model: the freshly built model of this run (modified in place).
    :param model_config: this run's model config.
    :param path: the parent checkpoint.
    :param model_factory: config dict -> model, to build the parent.
    :return: the ``init_from*`` / ``lineage`` facts for the model card.
    """
    loaded = load_checkpoint(Path(path), model_factory)
    parent = loaded.model.state_dict()
    own = model.state_dict()
    # Modules the model declares zero-started (their outputs begin at 0) may be new to the parent.
    prefixes = tuple(getattr(model, "warm_start_additions", lambda: [])())
    added = sorted(k for k in own if k not in parent and prefixes and k.startswith(prefixes))
    problems = describe_mismatch({k: v for k, v in own.items() if k not in added}, parent)
    if problems:
        raise TrainingConfigError(f"init_from: {path} does not fit the model being trained: " + "; ".join(problems))
    model.load_state_dict({**own, **parent}, strict=True)
    changes = [
        f"{k}: {loaded.model_config.get(k, '<absent>')!r} -> {model_config.get(k, '<absent>')!r}"
        for k in sorted(set(loaded.model_config) | set(model_config))
        if loaded.model_config.get(k, "<absent>") != model_config.get(k, "<absent>")
    ]
    modules = sorted({p.rstrip(".") for p in prefixes if any(k.startswith(p) for k in added)})
    link = f"{path} (weights {loaded.weights_sha256[:12]}, {loaded.training.get('global_step', '?')} steps)"
    parent_lineage = loaded.training.get("lineage")
    return {
        "init_from": str(path),
        "init_from_weights_sha256": loaded.weights_sha256,
        "init_from_config_changes": ", ".join(changes) if changes else "none",
        "init_from_new_parameters": f"{sum(own[k].numel() for k in added)} in {', '.join(modules)} (zero-started)" if added else "none",
        "lineage": f"{link} <- {parent_lineage}" if parent_lineage else link,
    }


def is_rank_zero() -> bool:
    """:return: whether this process is rank 0 of its run (always, without data parallelism); after
    ``fit`` the other ranks of a ddp run say False, so only one process reports."""
    from lightning.fabric.utilities.rank_zero import rank_zero_only

    return int(getattr(rank_zero_only, "rank", 0)) == 0


def fit(
    cfg: Union[DictConfig, Mapping[str, Any]],
    components: Optional[TrainingComponents] = None,
    callbacks: Sequence[Callback] = (),
) -> Path:
    """Train and export the best checkpoint.

    :param cfg: the composed training config (see ``config/training/default.yaml``).
    :param components: model-specific pieces; default BeTopNet's (:mod:`betop_planner.training.components`).
    :param callbacks: extra Lightning callbacks (progress reporting, early stop, ...).
    :return: path of the exported best checkpoint (its model card lies beside it).
    """
    cfg = _plain(cfg)
    if components is None:
        from betop_planner.training.components import betop_components

        components = betop_components(cfg)
    out = Path(cfg["output_dir"])
    out.mkdir(parents=True, exist_ok=True)
    tr = cfg["trainer"]
    if tr.get("num_threads"):
        torch.set_num_threads(int(tr["num_threads"]))
    L.seed_everything(int(cfg["seed"]), workers=True, verbose=False)
    train_loader, val_loader, summary = make_loaders(cfg, components.collate)
    model = components.model_factory(dict(components.model_config))
    lineage: Dict[str, object] = {}
    if cfg.get("init_from"):  # a resumed run's weights then come from its own last.ckpt
        lineage = warm_start(model, components.model_config, Path(str(cfg["init_from"])), components.model_factory)
    module = PlanningModule(
        model,
        components.loss_fn,
        components.extractor,
        optim_config(cfg),
        int(cfg["metrics"]["fde_step"]),
        float(cfg["metrics"]["miss_threshold"]),
        components.grad_terms,
    )
    command = cfg.get("command") or " ".join([Path(sys.executable).name] + sys.argv)
    exporter = BestCheckpointExporter(
        out / str(cfg["checkpoint"]["name"]),
        components.model_config,
        summary,
        str(cfg["checkpoint"]["monitor"]),
        str(cfg["checkpoint"]["mode"]),
        command,
    )
    exporter.loss_summary = dict(components.loss_summary or {})
    exporter.lineage = dict(lineage)
    exporter.batch_size = int(tr["batch_size"])
    val_sampler = val_loader.sampler if val_loader is not None else None
    extra: List[Callback] = []
    closed_loop = closed_loop_val_config(cfg.get("closed_loop_val"))
    if closed_loop is not None:
        extra.append(ClosedLoopValidation(closed_loop, out, components.model_config, summary, command, lineage))
    resume_state = ModelCheckpoint(
        dirpath=str(out / RESUME_DIR),
        save_last=True,
        save_top_k=0,
        every_n_train_steps=int(tr["every_n_train_steps"]) if tr.get("every_n_train_steps") else None,
    )
    loggers: List[Any] = [CSVLogger(save_dir=str(out), name="logs")]
    if cfg.get("logging", {}).get("tensorboard"):
        try:
            from lightning.pytorch.loggers import TensorBoardLogger

            loggers.append(TensorBoardLogger(save_dir=str(out), name="tb"))
        except ImportError as exc:  # optional dependency: keep training with the CSV log
            logger.warning("TensorBoard logging requested but unavailable (%s); logging to CSV only", exc)
    trainer = L.Trainer(
        max_epochs=int(tr["max_epochs"]),
        max_time=tr.get("max_time"),  # "DD:HH:MM:SS": bounded runs on a lent accelerator
        accelerator=str(tr["accelerator"]),
        devices=tr["devices"],
        strategy=str(tr.get("strategy") or "auto"),  # ddp: one process per device (gloo on CPU, nccl on GPU)
        num_nodes=int(tr.get("num_nodes") or 1),
        precision=tr["precision"],
        gradient_clip_val=float(tr["grad_clip"]) if tr.get("grad_clip") else None,
        gradient_clip_algorithm="norm",
        deterministic=bool(tr["deterministic"]),
        log_every_n_steps=int(tr["log_every_n_steps"]),
        limit_train_batches=tr.get("limit_train_batches"),
        limit_val_batches=tr.get("limit_val_batches"),
        callbacks=[exporter, DataPosition(train_loader.sampler, int(tr["batch_size"]), val_sampler), resume_state, *extra, *callbacks],
        logger=loggers,
        default_root_dir=str(out),
        enable_progress_bar=False,
        enable_model_summary=False,
        num_sanity_val_steps=0,
        use_distributed_sampler=False,
    )
    resume = _resume_path(cfg, out)
    if resume is not None:
        read_resume_state(Path(resume), module)
    trainer.fit(module, train_loader, val_loader, ckpt_path=resume)
    return exporter.path


def evaluate(
    checkpoint: Path,
    cache: Path,
    components: Optional[TrainingComponents] = None,
    batch_size: int = 32,
    fde_step: int = -1,
    miss_threshold: float = 2.0,
    shards: Optional[Sequence[int]] = None,
) -> Dict[str, float]:
    """Open-loop metrics of a checkpoint over a cache.

    :param checkpoint: our checkpoint file (loaded strictly).
    :param cache: cache directory.
    :param components: model factory / collate / extractor; default BeTopNet's.
    :param batch_size: samples per forward pass.
    :param fde_step: FDE / miss evaluation step.
    :param miss_threshold: [m] miss distance.
    :param shards: shard positions to evaluate (default all).
    :return: metric name -> value (keys as in :class:`MetricAccumulator`, plus ``num_samples``).
    """
    if components is None:
        from betop_planner.training.components import betop_components

        components = betop_components({})
    loaded = load_checkpoint(Path(checkpoint), components.model_factory, FEATURE_SPEC_VERSION)
    reader = CacheReader(Path(cache), FEATURE_SPEC_VERSION)
    dataset = ShardedDataset(reader, shards)
    sampler = ShardGroupedSampler(dataset.shard_sizes, shuffle=False, with_epoch=False)
    loader = DataLoader(dataset, batch_size, sampler=sampler, collate_fn=components.collate)
    acc = MetricAccumulator(fde_step, miss_threshold)
    model = loaded.model
    with torch.no_grad():
        for batch in loader:
            acc.update(components.extractor(model(batch), batch))
    metrics = acc.compute()
    metrics["num_samples"] = float(len(dataset))
    return metrics


def constant_velocity_metrics(
    cache: Path, fde_step: int = -1, miss_threshold: float = 2.0, shards: Optional[Sequence[int]] = None
) -> Dict[str, float]:
    """The same open-loop metrics for every agent (ego included) driving on at its present velocity:
    the baseline a trained model must beat.

    :param cache: cache directory.
    :param fde_step: FDE / miss evaluation step.
    :param miss_threshold: [m] miss distance.
    :param shards: shard positions to evaluate (default all).
    :return: ``ego_*`` and ``agent_*`` metric name -> value, plus ``num_samples``.
    """
    from betop_planner.training.metrics import constant_velocity_positions

    dataset = ShardedDataset(CacheReader(Path(cache), FEATURE_SPEC_VERSION), shards)
    acc = MetricAccumulator(fde_step, miss_threshold)
    for i in range(len(dataset)):
        s = dataset[i]
        num_steps = s["agent_future"].shape[1]
        present = s["agent_history"][:, -1]  # [A, 8] present states in the sample frame
        moved = constant_velocity_positions(present[:, EGO_VELOCITY], num_steps)[:, 0]  # [A, T, 2]
        others = present[1:, None, 0:2] + moved[1:]  # [A-1, T, 2] from each agent's present position
        mask = s["agent_future_mask"].astype(bool) & s["agent_mask"].astype(bool)[:, None]  # [A, T]
        acc.update(
            PredictionBatch(
                moved[None, EGO_SLOT : EGO_SLOT + 1],
                s["agent_future"][None, EGO_SLOT, :, :2],
                mask[None, EGO_SLOT],
                agent_preds=others[None, :, None],
                agent_target=s["agent_future"][None, 1:, :, :2],
                agent_target_mask=mask[None, 1:],
            )
        )
    metrics = acc.compute()
    metrics["num_samples"] = float(len(dataset))
    return metrics
