"""C_k, the short-term cost of each candidate, and the scores that rank them (paper appendix "Inference").

BeTopNet outputs M x M_J full 8 s ego plans (plan k = trunk m followed by its branch j, k =
m * M_J + j) with hierarchical scores. At inference the planner picks the candidate with the highest

    score_k = confidence_k - lambda_m * C_k

where ``confidence_k`` is the plan's probability (the paper: "probabilities, not raw logits"),
and ``C_k`` is the short-term cost:

- the repulsive potential phi = 1 / (1 + d) of the trunk at the nearest marginal prediction of
  any other agent, averaged over the trunk's steps (t <= t_b): the training loss's ``C_M``
  (:mod:`~betop_planner.model.costs`), with agent sizes the footprint clearance between the ego's
  box and each agent's box, cut off beyond the loss's 3 m;
- ``drivable_weight`` x the share of the candidate's tracked rollout that ego's footprint spends
  off the drivable area, and ``pdm_weight`` x (1 - its PDM score) against BeTopNet's own forecast
  (at-fault collisions, drivable area, driving direction, TTC, comfort, progress over 4 s). The
  paper's C_M cites PDM's short-term score for inference; the trunk's potential alone sees neither
  the kerb nor what the plan meets after the 3 s trunk (``docs/results.md``, 0.7.0 and 0.8.0).

The paper writes the combination as ``p + lambda_m C_M``; a cost that is added would reward
proximity, so the cost enters with a minus sign here (higher cost ranks lower). The trunk terms are
torch over a leading batch axis, so they are the loss's own functions.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Tuple

import numpy as np
import torch
from torch import Tensor

from betop_planner.common.state import DT, EgoIndex
from betop_planner.common.vehicle import PACIFICA, VehicleParameters
from betop_planner.maps.map_model import RoadMap
from betop_planner.metrics.pdm_scorer import PDMScores, ego_footprints
from betop_planner.model.costs import clearance_cost, trunk_marginal_clearance
from betop_planner.planners.betop.config import CAP_NONE, CostConfig, ForecastConfig
from betop_planner.planners.betop.context import ScenarioContext
from betop_planner.planners.betop.forecast import forecast_from_outputs
from betop_planner.planners.betop.inference import BeTopOutputs
from betop_planner.planners.pdm.observation import PDMObservation
from betop_planner.scene import Scene


class ScoringError(ValueError):
    """Scorer inputs have inconsistent shapes or invalid values."""


@dataclass(frozen=True)
class PlanScores:
    """Scores of the K = M x M_J plans of each sample.

    :param confidence: [B, K] confidence term.
    :param cost: [B, K] short-term cost C_k.
    :param score: [B, K] confidence - lambda_m * cost.
    :param best: [B] index of the highest score (first on ties).
    """

    confidence: Tensor
    cost: Tensor
    score: Tensor
    best: Tensor


def plan_confidence(plan_log_probs: Tensor) -> Tensor:
    """Confidence of each plan: its probability (the paper's "probabilities, not raw logits").

    :param plan_log_probs: [B, K] log p(m) + log p(j | m).
    :return: [B, K] confidence in [0, 1].
    """
    return plan_log_probs.exp()


def plan_costs(
    trunk_xy: Tensor,
    agent_xy: Tensor,
    agent_valid: Tensor,
    num_branches: int,
    radius: Optional[float] = None,
    agent_size: Optional[Tensor] = None,
    trunk_clearance: Optional[Tensor] = None,
) -> Tensor:
    """Cost C_k of each full plan: its trunk's worst-case marginal cost (every branch of a trunk shares it).

    :param trunk_xy: [B, M, t_b, 2] ego trunks; [B, M, t_b, 3] (x, y, heading) with ``agent_size``.
    :param agent_xy: [B, A, Mp, T, 2] marginal predictions (slot 0 = ego, ignored); with
        ``agent_size`` [B, A, Mp, T, 3].
    :param agent_valid: [B, A] bool.
    :param num_branches: M_J.
    :param radius: optional phi cut-off [m].
    :param agent_size: [B, A, 2] (length, width): footprint clearances (the planner's); None: point
        distances (the loss's, kept for hand-computed cases).
    :param trunk_clearance: [B, M, t_b] the trunks' per-step nearest distances when already
        computed (:func:`trunk_marginal_clearance` of the same inputs; the planner's safety net reads
        them too), else computed here.
    :return: [B, M * M_J] costs (plan k = m * M_J + j).
    """
    if trunk_clearance is None:
        trunk_clearance = trunk_marginal_clearance(trunk_xy, agent_xy, agent_valid, agent_size)
    marginal = clearance_cost(trunk_clearance, radius).mean(-1)  # [B, M]
    return marginal.repeat_interleave(num_branches, dim=1)  # [B, M * M_J]


def contingency_scores(confidence: Tensor, cost: Tensor, lambda_m: float) -> PlanScores:
    """score = confidence - lambda_m * cost.

    :param confidence: [B, K].
    :param cost: [B, K] (>= 0).
    :param lambda_m: cost weight (paper: 0.5).
    :return: the scores and the best plan per sample.
    """
    if confidence.shape != cost.shape:
        raise ScoringError(f"confidence {tuple(confidence.shape)} and cost {tuple(cost.shape)} must have the same shape")
    score = confidence - lambda_m * cost
    return PlanScores(confidence=confidence, cost=cost, score=score, best=score.argmax(dim=-1))


def offroad_fraction(road_map: RoadMap, plans: np.ndarray, vehicle: VehicleParameters = PACIFICA) -> np.ndarray:
    """Share of each plan's steps at which ego's footprint leaves the drivable area.

    PDM's short-term score, which the paper's C_M cites, zeroes a proposal whose footprint leaves
    the drivable area; the repulsive potential alone cannot see the kerb.

    :param road_map: the map.
    :param plans: [K, T, 3] rear-axle (x, y, heading) poses, world frame.
    :param vehicle: ego geometry.
    :return: [K] in [0, 1] (0: every corner on the drivable area at every step).
    """
    if plans.ndim != 3 or plans.shape[-1] != 3:
        raise ScoringError(f"plans must be [K, T, 3] poses, got shape {plans.shape}")
    _, corners = ego_footprints(plans, vehicle)  # [K, T, 4, 2] (poses are the states' first three fields)
    off = ~road_map.is_in_drivable_area(corners).all(-1)  # [K, T]
    return off.mean(-1) if plans.shape[1] else np.zeros(len(plans))


def pdm_combined_scores(pdm_score: Tensor, confidence: Tensor, weight: float) -> Tensor:
    """The authors' released ranking: PDM score + weight x softmax(confidence) over the candidates.

    :param pdm_score: [N] PDM scores of the candidates.
    :param confidence: [N] their confidences.
    :param weight: softmax weight (authors: 0.3).
    :return: [N] combined scores.
    """
    if pdm_score.shape != confidence.shape:
        raise ScoringError(f"pdm_score {tuple(pdm_score.shape)} and confidence {tuple(confidence.shape)} differ in shape")
    return pdm_score + weight * torch.softmax(confidence, dim=-1)


def pdm_scores(
    context: ScenarioContext,
    scene: Scene,
    out: BeTopOutputs,
    simulated: np.ndarray,
    forecast: ForecastConfig,
    observation_modes: str,
    vehicle: VehicleParameters,
) -> PDMScores:
    """PDM's scores of tracked rollouts against BeTopNet's own agent forecast.

    :param context: the scenario (its scorer must exist; its collided agents are updated).
    :param scene: the present scene. :param out: the network's outputs on it.
    :param simulated: [N, S + 1, EgoIndex.SIZE] tracked rollouts (the present first).
    :param forecast: which forecast. :param observation_modes: how it becomes occupancy.
    :param vehicle: ego geometry.
    :return: the scores.
    """
    assert context.scorer is not None  # callers check that the PDM term is on
    ego = scene.ego_state
    steps = simulated.shape[1] - 1
    # the network's own forecast: BeTop-PDM's reversal hold, off-route mean and speed cap each
    # lost in this planner's PDM term (docs/results.md, "Retired in 0.10.0")
    agents = forecast_from_outputs(
        out,
        scene,
        steps,
        DT,
        forecast.mode,
        forecast.num_interactive,
        out.raw["branch"].shape[2],
        no_reversing=False,
        mean_off_route=False,
        cap_off_route=CAP_NONE,
    )
    observation = PDMObservation.from_forecast(agents, ego, tuple(context.collided), observation_modes, vehicle)
    context.collided.update(observation.collided_track_ids)
    centreline = context.centreline(ego, float(np.abs(simulated[:, -1, :2] - ego[:2]).sum(-1).max()))
    return context.scorer.score(simulated, observation, centreline, DT)


def rollout_cost(
    context: ScenarioContext,
    scene: Scene,
    out: BeTopOutputs,
    states: Optional[np.ndarray],
    num_candidates: int,
    cost: CostConfig,
    forecast: ForecastConfig,
    vehicle: VehicleParameters,
) -> Tuple[np.ndarray, Optional[PDMScores]]:
    """The terms of C_k on how ego would drive each candidate (one tracked rollout each):
    ``drivable_weight`` x its off-road share + ``pdm_weight`` x (1 - its PDM score).

    :param states: [K, S + 1, EgoIndex.SIZE] tracked rollouts, or None when neither term is on
        (:func:`rollout_terms_on`).
    :param num_candidates: K.
    :return: ([K] costs, zeros when both terms are off; the PDM scores, None when that term is off).
    """
    total = np.zeros(num_candidates)
    if states is None:
        return total, None
    use_drivable = cost.drivable_weight > 0.0 and context.road_map is not None
    pdm = pdm_scores(context, scene, out, states, forecast, cost.observation_modes, vehicle) if pdm_term_on(context, cost) else None
    if use_drivable:
        assert context.road_map is not None
        # the PDM scorer has tested the same footprints against the drivable area already
        off = (
            pdm.offroad_steps[:, 1:].mean(-1)
            if pdm is not None
            else offroad_fraction(context.road_map, states[:, 1:, : EgoIndex.HEADING + 1], vehicle)
        )  # [K], the steps after the present
        total += cost.drivable_weight * off
    if pdm is not None:
        total += cost.pdm_weight * (1.0 - pdm.score)
    return total, pdm


def pdm_term_on(context: ScenarioContext, cost: CostConfig) -> bool:
    """:return: whether C_k carries the PDM term this scenario (a positive weight and a route to score on)."""
    return cost.pdm_weight > 0.0 and context.scorer is not None


def rollout_terms_on(context: ScenarioContext, cost: CostConfig) -> bool:
    """:return: whether any term of C_k needs the candidates' tracked rollouts."""
    return (cost.drivable_weight > 0.0 and context.road_map is not None) or pdm_term_on(context, cost)


def trunk_cost(trunk: Tensor, out: BeTopOutputs, agent_xy: Tensor, size: Tensor, radius: Optional[float], dtype: torch.dtype) -> Tensor:
    """The repulsive cost of extra candidates' trunks (one per candidate, not shared by branches).

    :param trunk: [1, E, t_b, 3] their first t_b poses, ego frame. :param agent_xy: [1, A, M, T, 3]
    predictions. :param size: [1, A, 2] agent sizes. :param radius: phi's cut-off. :param dtype: of the result.
    :return: [1, E] costs.
    """
    clearance = trunk_marginal_clearance(trunk, agent_xy, out.raw["agent_valid"], size)  # [1, E, t_b]
    return clearance_cost(clearance, radius).mean(-1).to(dtype)  # [1, E]
