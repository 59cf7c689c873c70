"""The contingency-branch scorer of the BeTop planner (paper appendix "Inference").

BeTopNet outputs M x M_J full 8 s ego plans (plan k = trunk m followed by its branch j, k =
m * M_J + j) with hierarchical scores. At inference the planner picks the full plan with the
highest

    score_k = confidence_k - lambda_m * C_k

where ``confidence_k`` is the plan's probability (the paper: "probabilities, not raw logits"),
and ``C_k`` is the short-term cost of its trunk: the repulsive potential phi = 1 / (1 + d) at
the nearest marginal prediction of any other agent, averaged over the trunk's steps (t <= t_b)
— the same ``C_M`` the training loss uses (:mod:`~betop_planner.model.costs`): with agent
sizes (the planner's), the footprint clearance between the ego's box and each agent's box, cut
off beyond the loss's 3 m. The imminent-collision safety net reads the same clearances.

The paper writes the combination as ``p + lambda_m C_M``; a cost that is added would reward
proximity, so the cost enters with a minus sign here (higher cost ranks lower).

Everything is torch over a leading batch axis so the costs are the loss's own functions.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Tuple

import numpy as np
import torch
from torch import Tensor

from betop_planner.common.geometry import (
    arc_length,
    interpolate_polyline,
    path_stations,
    poses_at_stations,
    project_points,
)
from betop_planner.common.vehicle import PACIFICA, VehicleParameters
from betop_planner.maps.map_model import RoadMap
from betop_planner.metrics.pdm_scorer import ego_footprints
from betop_planner.model.costs import clearance_cost, trunk_marginal_clearance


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


def braked_along_path(plans: np.ndarray, speed: float, decel: float, dt: float) -> np.ndarray:
    """Each plan's path driven with a constant deceleration from the present speed to a stop.

    The model's plans carry its own speed profile; in a junction where every profile meets an
    agent, the same path at a braking profile is the option PDM-Closed always has (its slowest
    proposal) and a 36-plan set may lack.

    :param plans: [E, T, 3] (x, y, heading) poses at steps 1..T, in the frame whose origin is the
        present rear-axle pose (ego frame).
    :param speed: [m/s] present speed (negative treated as 0).
    :param decel: [m/s^2] deceleration (> 0).
    :param dt: [s] step.
    :return: [E, T, 3] poses at the same steps along each path (the path's end holds past its length).
    """
    if plans.ndim != 3 or plans.shape[-1] != 3:
        raise ScoringError(f"plans must be [E, T, 3] poses, got shape {plans.shape}")
    if not (np.isfinite(decel) and decel > 0):
        raise ScoringError(f"decel must be positive, got {decel!r}")
    num, steps = plans.shape[:2]
    v0 = max(float(speed), 0.0) if np.isfinite(speed) else 0.0
    t = np.arange(1, steps + 1) * dt  # [T]
    t_stop = v0 / decel
    travelled = np.where(t < t_stop, v0 * t - 0.5 * decel * t**2, 0.5 * v0 * t_stop)  # [T]
    path = np.concatenate([np.zeros((num, 1, 3)), plans], 1)  # [E, T + 1, 3], the present first
    return poses_at_stations(path, path_stations(path), np.broadcast_to(travelled, (num, steps)))


def along_centreline(plans: np.ndarray, present: np.ndarray, centreline: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Each plan's distance over time driven along the route's centreline.

    The mirror image of :func:`braked_along_path` (the plan's path at another speed): the plan's
    own speed profile on the route's path. Where the network's path is what fails (a turn whose
    tracked rollout leaves the road, a drift across the centre line, a plan from standstill that
    moves sideways), its timing may still be the right one; PDM-Closed's proposals are always
    on this path.

    :param plans: [E, T, 3] (x, y, heading) poses at steps 1..T, world frame.
    :param present: [>= 2] present rear-axle pose (x, y, ...), world frame.
    :param centreline: [Q, 2] the route's centreline around ego, Q >= 2, world frame.
    :return: ([E, T, 3] poses on the centreline at the plans' travelled distances from ego's
        projection onto it, clamped to its end; [E] whether the centreline holds each plan's
        whole travel, i.e. it was not clamped).
    """
    if plans.ndim != 3 or plans.shape[-1] != 3:
        raise ScoringError(f"plans must be [E, T, 3] poses, got shape {plans.shape}")
    if centreline.ndim != 2 or centreline.shape[0] < 2 or centreline.shape[1] != 2:
        raise ScoringError(f"centreline must be [Q >= 2, 2] points, got shape {centreline.shape}")
    start = np.broadcast_to(np.asarray(present, dtype=np.float64)[:2], (len(plans), 1, 2))
    path = np.concatenate([start, plans[..., :2]], 1)  # [E, T + 1, 2], the present first
    travelled = np.cumsum(np.linalg.norm(np.diff(path, axis=1), axis=-1), -1)  # [E, T], monotone
    station0, _, _ = project_points(centreline, np.asarray(present, dtype=np.float64)[:2])
    stations = float(station0) + travelled  # [E, T]
    return interpolate_polyline(centreline, stations), stations[:, -1] <= arc_length(centreline)[-1]


def nearest_agent_distance(
    trunk_xy: Tensor,
    agent_xy: Tensor,
    agent_valid: Tensor,
    num_steps: int,
    agent_size: Optional[Tensor] = None,
    trunk_clearance: Optional[Tensor] = None,
) -> Tensor:
    """Distance of each trunk to the nearest predicted agent mode over its first steps.

    :param trunk_xy: [B, M, >= num_steps, 2] ego trunks ([..., 3] with heading, with ``agent_size``).
    :param agent_xy: [B, A, Mp, >= num_steps, 2] marginal predictions (slot 0 = ego, ignored;
        [..., 3] with ``agent_size``).
    :param agent_valid: [B, A] bool.
    :param num_steps: steps checked (from the first future step).
    :param agent_size: [B, A, 2] (length, width): footprint clearance (0 = the boxes overlap);
        None: rear axle to box centre.
    :param trunk_clearance: [B, M, >= num_steps] per-step nearest distances when already computed.
    :return: [B, M] minimum distance [m] (FAR_DISTANCE with no other agent).
    """
    if trunk_clearance is None:
        trunk_clearance = trunk_marginal_clearance(trunk_xy[:, :, :num_steps], agent_xy, agent_valid, agent_size)
    return trunk_clearance[:, :, :num_steps].amin(dim=-1)


def imminent_collision(
    trunk_xy: Tensor,
    agent_xy: Tensor,
    agent_valid: Tensor,
    num_steps: int,
    threshold: float,
    agent_size: Optional[Tensor] = None,
    trunk_clearance: Optional[Tensor] = None,
) -> Tensor:
    """Every trunk passes within ``threshold`` of some predicted agent mode within its first steps.

    :param trunk_xy: [B, M, t_b, 2] ([..., 3] with ``agent_size``).
    :param agent_xy: [B, A, Mp, T, 2] ([..., 3] with ``agent_size``).
    :param agent_valid: [B, A] bool.
    :param num_steps: steps checked.
    :param threshold: [m] distance (footprint clearance with ``agent_size``) counted as a collision.
    :param agent_size: [B, A, 2] or None (see :func:`nearest_agent_distance`).
    :param trunk_clearance: [B, M, >= num_steps] per-step nearest distances when already computed.
    :return: [B] bool.
    """
    nearest = nearest_agent_distance(trunk_xy, agent_xy, agent_valid, num_steps, agent_size, trunk_clearance)
    return (nearest < threshold).all(dim=-1)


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


__all__ = [
    "PlanScores",
    "ScoringError",
    "plan_confidence",
    "plan_costs",
    "contingency_scores",
    "along_centreline",
    "nearest_agent_distance",
    "imminent_collision",
    "braked_along_path",
    "offroad_fraction",
    "pdm_combined_scores",
]
