"""BeTopNet from a config: the one model factory used by training, checkpoints and planners."""

from __future__ import annotations

import dataclasses
from typing import Any, Dict, Mapping, Optional

from torch import nn

from betop_planner.common.overrides import dataclass_from


def model_config_dict(overrides: Optional[Mapping[str, Any]] = None) -> Dict[str, object]:
    """:param overrides: ModelConfig fields to change. :return: the full config as a dict."""
    from betop_planner.model import ModelConfig

    return dataclasses.asdict(dataclass_from(ModelConfig, dict(overrides or {}), "model"))


def betop_model_factory(config: Mapping[str, Any]) -> nn.Module:
    """A fresh BeTopNet from a stored config.

    Fields a stored config lacks take :data:`~betop_planner.model.config.LEGACY_FIELD_VALUES`
    (what the model was trained with before the field existed), not today's defaults.

    :param config: a ModelConfig as a dict (as stored in checkpoints).
    :return: a fresh BeTopNet."""
    from betop_planner.model import BeTopNet, ModelConfig
    from betop_planner.model.config import LEGACY_FIELD_VALUES

    filled = {**LEGACY_FIELD_VALUES, **dict(config)}
    return BeTopNet(dataclass_from(ModelConfig, filled, "model config"))
