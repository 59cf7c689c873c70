"""PDM-Closed (Dauner et al., "Parting with Misconceptions about Learning-based Vehicle Motion Planning")
with a pluggable motion model: forecast -> proposals -> LQR + bicycle forecast -> PDM scorer."""

from __future__ import annotations

from betop_planner.metrics.pdm_scorer import PDMScorer, PDMScorerConfig, PDMScores
from betop_planner.planners.pdm.motion_models import (
    AgentForecast,
    ConstantVelocityMotionModel,
    LogReplayMotionModel,
    MotionModel,
)
from betop_planner.planners.pdm.observation import PDMObservation
from betop_planner.planners.pdm.pdm_closed import PDMClosedConfig, PDMClosedPlanner

__all__ = [
    "AgentForecast",
    "ConstantVelocityMotionModel",
    "LogReplayMotionModel",
    "MotionModel",
    "PDMObservation",
    "PDMClosedConfig",
    "PDMClosedPlanner",
    "PDMScorer",
    "PDMScorerConfig",
    "PDMScores",
]
