"""Which candidate the BeTop planner outputs.

- ``"contingency"`` (the paper's inference): the highest confidence - lambda_m x C_k over every
  eligible candidate (``cost.py``, ``candidates.py``).
- ``"pdm"`` (what the authors' released planner does): the ``pdm_top_k`` most confident network
  plans are tracked for ``pdm_steps`` and ranked by PDM score against BeTopNet's own forecast +
  ``pdm_confidence_weight`` x softmax(confidence).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from betop_planner.common.vehicle import VehicleParameters
from betop_planner.planners.betop.candidates import Candidates
from betop_planner.planners.betop.config import BeTopPlannerConfig
from betop_planner.planners.betop.context import ScenarioContext
from betop_planner.planners.betop.cost import contingency_scores, pdm_combined_scores, pdm_scores
from betop_planner.planners.betop.inference import BeTopOutputs
from betop_planner.planners.betop.rollout import tracked_states
from betop_planner.scene import Scene


@dataclass(frozen=True)
class Selection:
    """:param scores: [K] each candidate's ranking score (-inf: not ranked).
    :param cost: [K] C_k (NaN in "pdm" selection). :param chosen: the output's index.
    :param source: where it came from (``plan_sources.PLAN_SOURCES``)."""

    scores: np.ndarray
    cost: np.ndarray
    chosen: int
    source: str


def select_contingency(cands: Candidates, rollout: np.ndarray, ineligible: np.ndarray, lambda_m: float) -> Selection:
    """:param cands: the candidates (their trunk costs inside).
    :param rollout: [K] the rollout terms of C_k. :param ineligible: [K] candidates their source's rule excludes.
    :param lambda_m: the cost's weight.
    :return: the highest confidence - lambda_m C_k."""
    rollout = rollout.copy()
    rollout[ineligible] = np.inf
    cost = cands.cost + torch.as_tensor(rollout, dtype=cands.cost.dtype)[None]  # [1, K]
    scored = contingency_scores(cands.confidence, cost, lambda_m)
    chosen = int(scored.best[0])
    return Selection(scored.score[0].double().numpy(), cost[0].double().numpy(), chosen, cands.source(chosen))


def select_pdm(
    cands: Candidates, context: ScenarioContext, scene: Scene, out: BeTopOutputs, config: BeTopPlannerConfig, vehicle: VehicleParameters
) -> Selection:
    """:param cands: the network's plans. :return: the authors' released ranking's choice."""
    sel = config.selection
    confidence = cands.confidence[0]  # [K]
    top = torch.argsort(confidence, descending=True, stable=True)[: sel.pdm_top_k].numpy()  # [N]
    simulated = tracked_states(scene.ego_state, cands.world[top], sel.pdm_steps, vehicle)
    pdm = pdm_scores(context, scene, out, simulated, config.forecast, config.cost.observation_modes, vehicle)
    combined = pdm_combined_scores(torch.as_tensor(pdm.score), confidence[top].double(), sel.pdm_confidence_weight)
    scores = np.full(len(cands.world), -np.inf)
    scores[top] = combined.numpy()
    chosen = int(top[int(torch.argmax(combined))])
    return Selection(scores, np.full(len(scores), np.nan), chosen, cands.source(chosen))
