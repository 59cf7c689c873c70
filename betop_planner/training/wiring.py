"""Wires the real pieces into the training pipeline: scenario generator -> feature builder ->
cache, and BeTopNet + its losses -> trainer. The cache, dataset, trainer and checkpoint modules
only see callables; this is the one place that names the concrete implementations.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Tuple

import torch
from torch import Tensor, nn

from betop_planner.features.spec import FeatureSpec
from betop_planner.training.cache import CacheConfig, build_cache
from betop_planner.training.metrics import PredictionBatch

REAL_MODULES = (
    "betop_planner.scenarios.generator",
    "betop_planner.features.builder",
    "betop_planner.features.collate",
    "betop_planner.model",
    "betop_planner.training.losses",
)
BUILDER_ID = "betop_planner.features.builder.build_sample"
EGO_SLOT = 0


class WiringError(ValueError):
    """A config names a model / loss / spec field that does not exist."""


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


def _dataclass_from(cls: type, overrides: Mapping[str, Any], what: str) -> Any:
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(overrides) - names)
    if unknown:
        raise WiringError(f"{what}: unknown field(s) {unknown}; valid fields: {sorted(names)}")
    return cls(**dict(overrides))


def feature_spec(overrides: Optional[Mapping[str, Any]] = None) -> FeatureSpec:
    """:param overrides: FeatureSpec fields to change. :return: the spec."""
    return _dataclass_from(FeatureSpec, dict(overrides or {}), "spec")


def log_factory(scenario_type: str, seed: int):
    """:param scenario_type: type name. :param seed: seed. :return: the generated ScenarioLog (picklable top-level function)."""
    from betop_planner.scenarios.generator import generate

    return generate(scenario_type, int(seed))


def sample_builder(spec: FeatureSpec):
    """:param spec: sizes. :return: picklable ``(log, iteration) -> sample`` calling the real builder."""
    from betop_planner.features.builder import build_sample

    return functools.partial(build_sample, spec=spec)


def scenario_list(build: Mapping[str, Any]) -> List[Tuple[str, int]]:
    """Scenarios of a cache build: (type, seed) pairs, a ``type:seeds,...`` string (or a list of its
    entries), or a named suite.

    :param build: the ``data.build`` node (``scenarios`` or ``suite``).
    :return: [(scenario type, seed)].
    """
    explicit = build.get("scenarios")
    if explicit:
        # Hydra reads an unquoted `a,b` as a sweep, so a list of entries ([train,train_large]) is
        # accepted as well as the quoted string 'train,train_large'.
        if isinstance(explicit, str) or all(isinstance(e, str) for e in explicit):
            from betop_planner.scenarios.suites import parse_scenarios

            text = explicit if isinstance(explicit, str) else ",".join(explicit)
            return [(str(t), int(s)) for t, s in parse_scenarios(text)]
        return [(str(t), int(s)) for t, s in explicit]
    if build.get("suite"):
        from betop_planner.scenarios import suites

        return [(str(t), int(s)) for t, s in suites.suite(str(build["suite"]))]
    raise WiringError("data.build: set `suite` (a named suite) or `scenarios` to build a cache")


def has_nuplan_source(build: Mapping[str, Any]) -> bool:
    """:param build: the ``data.build`` node. :return: whether it names nuPlan scenarios (devkit overrides)."""
    return bool((build.get("nuplan") or {}).get("overrides"))


def cache_build_requested(build: Mapping[str, Any]) -> bool:
    """:param build: the ``data.build`` node. :return: whether it names scenarios to cache (any source)."""
    return bool(build.get("suite") or build.get("scenarios") or has_nuplan_source(build))


def build_cache_from_config(cfg: Mapping[str, Any]) -> Dict[str, object]:
    """Build (or resume) ``data.cache_dir`` from ``data.build`` with the real generator and builder,
    or, when ``data.build.nuplan.overrides`` names a devkit scenario builder + filter, from nuPlan
    scenarios (:mod:`betop_planner.nuplan.cache_source`; needs the devkit).

    :param cfg: training config (``data.cache_dir``, ``data.build``; optional ``spec`` overrides).
    :return: the cache manifest.
    """
    data = cfg["data"]
    build = data["build"]
    if has_nuplan_source(build):
        from betop_planner.nuplan.cache_source import build_cache_from_nuplan_config  # needs the devkit

        return build_cache_from_nuplan_config(cfg)
    spec = feature_spec(cfg.get("spec"))
    config = CacheConfig(
        sample_every=int(build.get("sample_every", 10)),
        scenarios_per_shard=int(build.get("scenarios_per_shard", 16)),
        codec=str(build.get("codec", "deflate")),
        builder_id=BUILDER_ID,
    )
    return build_cache(
        Path(data["cache_dir"]),
        scenario_list(build),
        log_factory,
        sample_builder(spec),
        config,
        spec,
        workers=int(build.get("workers", 1)),
    )


def model_config_dict(overrides: Optional[Mapping[str, Any]] = None) -> Dict[str, object]:
    """:param overrides: ModelConfig fields to change. :return: the full config as a dict."""
    from betop_planner.model import ModelConfig

    return dataclasses.asdict(_dataclass_from(ModelConfig, dict(overrides or {}), "model"))


def betop_model_factory(config: Mapping[str, Any]) -> nn.Module:
    """A fresh BeTopNet from a stored config.

    Fields a stored config lacks take :data:`~betop_planner.model.config.LEGACY_FIELD_VALUES`
    (what the model was trained with before the field existed), not today's defaults.

    :param config: a ModelConfig as a dict (as stored in checkpoints).
    :return: a fresh BeTopNet."""
    from betop_planner.model import BeTopNet, ModelConfig
    from betop_planner.model.config import LEGACY_FIELD_VALUES

    filled = {**LEGACY_FIELD_VALUES, **dict(config)}
    return BeTopNet(_dataclass_from(ModelConfig, filled, "model config"))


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
    return BeTopLoss(_dataclass_from(LossConfig, fields, "loss"))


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
