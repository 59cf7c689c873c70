"""BeTopNet model (planning variant): config, encoder, synergistic decoder, heads."""

from __future__ import annotations

from betop_planner.model.betopnet import BeTopNet, validate_batch
from betop_planner.model.config import ModelConfig, ModelConfigError
from betop_planner.model.encoder import InputError

__all__ = ["BeTopNet", "ModelConfig", "ModelConfigError", "InputError", "validate_batch"]
