"""BeTopNet's pieces for the trainer: the model factory, its loss, the metric extractor and the
collate function. The cache, dataset, trainer and checkpoint modules only see callables; this is
the one place that names BeTopNet's concrete implementations for training.
"""

from __future__ import annotations

import dataclasses
import importlib
from typing import Any, Dict, List, Mapping, Optional

import torch
from torch import Tensor

from betop_planner.common.overrides import WiringError, dataclass_from
from betop_planner.model.build import betop_model_factory, model_config_dict
from betop_planner.training.metrics import PredictionBatch

REAL_MODULES = (
    "betop_planner.scenarios.generator",
    "betop_planner.features.builder",
    "betop_planner.features.collate",
    "betop_planner.model",
    "betop_planner.training.losses",
)
EGO_SLOT = 0

# WiringError is re-exported: the loss and model factories raise it for unknown config fields.
__all__ = [
    "BeTopLoss",
    "WiringError",
    "betop_components",
    "betop_extractor",
    "betop_loss_fn",
    "betop_model_factory",
    "missing_modules",
    "model_config_dict",
    "real_modules_available",
]


def missing_modules() -> List[str]:
    """:return: the real pipeline modules that cannot be imported here."""
    missing = []
    for name in REAL_MODULES:
        try:
            importlib.import_module(name)
        except ImportError:
            missing.append(name)
    return missing


def real_modules_available() -> bool:
    """:return: True when generator, builder, collate, model and losses all import."""
    return not missing_modules()


@dataclasses.dataclass(frozen=True)
class BeTopLoss:
    """Picklable loss callable bound to a LossConfig.

    :param config: a ``LossConfig``.
    """

    config: Any

    def __call__(self, outputs: Dict[str, Any], batch: Dict[str, Tensor]) -> Dict[str, Tensor]:
        """:param outputs: BeTopNet outputs. :param batch: feature batch. :return: named losses incl. ``total``."""
        from betop_planner.training.losses import betop_loss

        return betop_loss(outputs, batch, self.config)

    def weighted_terms(self, losses: Dict[str, Tensor]) -> Dict[str, Tensor]:
        """:param losses: this loss's output. :return: imitation, lambda_1 x topology, lambda_2 x contingency."""
        from betop_planner.training.grad_shares import weighted_terms

        return weighted_terms(losses, self.config.topology_weight, self.config.contingency_weight)


def betop_loss_fn(model_config: Mapping[str, Any], overrides: Optional[Mapping[str, Any]] = None) -> BeTopLoss:
    """The loss bound to the model's sizes (t_b, K_M) unless overridden.

    :param model_config: the model config dict.
    :param overrides: LossConfig fields to change.
    :return: the loss callable.
    """
    from betop_planner.training.losses import LossConfig

    names = {f.name for f in dataclasses.fields(LossConfig)}
    shared = ("branch_steps", "num_interactive")  # sizes the loss may repeat from the model
    fields = {k: model_config[k] for k in shared if k in names and k in model_config}
    fields.update(dict(overrides or {}))
    return BeTopLoss(dataclass_from(LossConfig, fields, "loss"))


def betop_extractor(outputs: Dict[str, Any], batch: Dict[str, Tensor]) -> PredictionBatch:
    """BeTopNet outputs -> metric inputs.

    Ego plans are the M x M_J full plans with their log-probabilities as scores; agent
    predictions are the other slots' M marginal modes. Topology logits are taken from each
    agent's winning mode (lowest ADE of its marginal trajectory, as in the loss) against the
    ``topo_agent`` labels, over the authors' pairs: rows of agents with a future that move (a
    non-mover's row is zero by definition), columns of other valid agents.

    :param outputs: ``BeTopNet.forward`` output.
    :param batch: the collated batch with targets.
    :return: numpy metric inputs.
    """
    with torch.no_grad():
        future = batch["agent_future"][..., :2].float()  # [B, A, T, 2]
        agent_valid = outputs["agent_valid"]  # [B, A]
        fmask = batch["agent_future_mask"] & agent_valid[:, :, None]  # [B, A, T]
        traj = outputs["agent_traj"][..., :2]  # [B, A, M, T, 2]
        dist = (traj - future[:, :, None]).norm(dim=-1)  # [B, A, M, T]
        m = fmask[:, :, None].float()
        ade = (dist * m).sum(-1) / m.sum(-1).clamp(min=1.0)  # [B, A, M]
        winner = ade.argmin(-1)  # [B, A]
        topo = outputs["topo_agent_logits"]  # [B, A, M, A]
        b, a, _, a2 = topo.shape
        index = winner[:, :, None, None].expand(b, a, 1, a2)
        topo_win = topo.gather(2, index).squeeze(2)  # [B, A, A]
        from betop_planner.training.losses import movers

        has_future = fmask.any(-1)  # [B, A]
        rows = has_future & movers(batch["agent_future"].float(), fmask)
        eye = torch.eye(a, dtype=torch.bool, device=topo.device)[None]
        pair = rows[:, :, None] & agent_valid[:, None, :a2] & ~eye[:, :, :a2]  # [B, A, A]
        labels = batch["topo_agent"][:, :a, :a2]
        return PredictionBatch(
            ego_plans=outputs["plan"][..., :2].cpu().numpy(),
            ego_target=future[:, EGO_SLOT].cpu().numpy(),
            ego_target_mask=fmask[:, EGO_SLOT].cpu().numpy(),
            ego_plan_scores=outputs["plan_log_probs"].cpu().numpy(),
            ego_num_branches=int(outputs["branch_logits"].shape[-1]),
            agent_preds=traj[:, 1:].cpu().numpy(),
            agent_target=future[:, 1:].cpu().numpy(),
            agent_target_mask=fmask[:, 1:].cpu().numpy(),
            agent_scores=outputs["agent_logits"][:, 1:].cpu().numpy(),
            topo_logits=topo_win.cpu().numpy(),
            topo_labels=labels.cpu().numpy(),
            topo_mask=pair.cpu().numpy(),
        )


def betop_components(cfg: Mapping[str, Any]):
    """:param cfg: training config (``model`` and ``loss`` overrides). :return: TrainingComponents for BeTopNet."""
    from betop_planner.features.collate import collate_samples
    from betop_planner.training.trainer import TrainingComponents

    model_config = model_config_dict(cfg.get("model"))
    loss_fn = betop_loss_fn(model_config, cfg.get("loss"))
    return TrainingComponents(
        model_factory=betop_model_factory,
        model_config=model_config,
        loss_fn=loss_fn,
        extractor=betop_extractor,
        collate=collate_samples,
        grad_terms=loss_fn.weighted_terms,
        loss_summary=dataclasses.asdict(loss_fn.config),
    )
