"""The candidates the BeTop planner ranks, source by source, each with its own eligibility rule.

- **network**: BeTopNet's M x M_J full plans (always eligible), each with its trunk's repulsive cost.
- **braked** (``candidates.braked`` E > 0): the paths of the E most confident plans driven at
  ``brake_decel`` to a stop, each with its source's confidence and its own trunk cost. Where the
  network's speed profiles meet an agent, the same path braked is the option PDM-Closed's proposal
  set always holds (``docs/results.md``, 0.9.0). Eligible only where its source collides in the PDM
  term's rollout: a braked path is an alternative to a plan that meets an agent, not to one that
  leaves the road or lags (measured on val: otherwise ego stops short in zipper merges).
- **centreline** (``candidates.centreline`` E > 0): the speed profiles of the E most confident plans
  driven along the route's centreline (the PDM term's progress reference). Where the network's path
  is what fails (a turn cut across the kerb, a drift over the centre line beside a cyclist, a merge
  that overshoots the target lane) its timing is kept on the path PDM-Closed's proposals follow
  (``docs/results.md``, 0.9.4). Eligible only where that path holds the candidate's whole 8 s
  travel: where ego's lane ends and the route goes on in the next one, a candidate would stop at
  the lane's end, keeping neither the plan's timing nor its lane change.

Both extra sources need the PDM term (their rules read its rollout and its centreline), so they are
built only where it is on.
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
    to_global_poses,
    to_local_poses,
)
from betop_planner.common.state import DT, EgoIndex
from betop_planner.metrics.pdm_scorer import PDMScores
from betop_planner.planners.betop.config import CandidatesConfig
from betop_planner.planners.betop.context import ScenarioContext
from betop_planner.planners.betop.cost import ScoringError, trunk_cost
from betop_planner.planners.betop.inference import BeTopOutputs
from betop_planner.planners.plan_sources import SOURCE_BRAKED, SOURCE_CENTRELINE, SOURCE_NETWORK_OTHER, SOURCE_NETWORK_TOP1
from betop_planner.scene import Scene

POSE = [0, 1, 5]  # x, y, heading among the network's 6 trajectory channels


@dataclass(frozen=True)
class Candidates:
    """The candidates of one step, the network's plans first, then the braked paths, then the centreline ones.

    :param world: [K, T, 3] rear-axle (x, y, heading) poses at steps 1..T, world frame.
    :param confidence: [1, K] each one's confidence (an extra candidate carries its source plan's).
    :param cost: [1, K] each one's trunk cost (the network's plans: their trunk's, shared by its branches).
    :param num_network: the network's plans among the K.
    :param braked_sources: [E_b] the source plan of each braked path.
    :param centreline_fits: [E_c] whether the route's path holds each centreline candidate's whole travel.
    """

    world: np.ndarray
    confidence: Tensor
    cost: Tensor
    num_network: int
    braked_sources: np.ndarray
    centreline_fits: np.ndarray

    def ineligible(self, pdm: Optional[PDMScores]) -> np.ndarray:
        """Each source's eligibility rule (the module docstring).

        :param pdm: the PDM term's scores of every candidate's rollout (None: no extra candidates exist).
        :return: [K] bool, the candidates that may not be chosen.
        """
        out = np.zeros(len(self.world), dtype=bool)
        first_braked = self.num_network
        if len(self.braked_sources):
            assert pdm is not None  # braked paths exist only where the PDM term is on
            out[first_braked : first_braked + len(self.braked_sources)] = pdm.no_collision[self.braked_sources] > 0.0
        if len(self.centreline_fits):
            out[len(self.world) - len(self.centreline_fits) :] = ~self.centreline_fits
        return out

    def source(self, k: int) -> str:
        """:param k: a candidate's index. :return: where it came from (one of ``plan_sources.PLAN_SOURCES``)."""
        if k < self.num_network:
            top1 = int(torch.argsort(self.confidence[0, : self.num_network], descending=True, stable=True)[0])
            return SOURCE_NETWORK_TOP1 if k == top1 else SOURCE_NETWORK_OTHER
        return SOURCE_BRAKED if k < self.num_network + len(self.braked_sources) else SOURCE_CENTRELINE


def network_plans_world(out: BeTopOutputs) -> np.ndarray:
    """:return: [K, T, 3] every network plan's rear-axle (x, y, heading) in the world frame."""
    plan = out.raw["plan"][0].double().numpy()  # [K, T, 6] ego frame
    return to_global_poses(plan[..., POSE], out.ego_pose)


def network_candidates(out: BeTopOutputs, confidence: Tensor, cost: Tensor) -> Candidates:
    """:param confidence: [1, K]. :param cost: [1, K] trunk costs. :return: the network's plans alone."""
    empty = np.zeros(0, dtype=np.int64)
    return Candidates(network_plans_world(out), confidence, cost, out.raw["plan"].shape[1], empty, np.zeros(0, dtype=bool))


def with_extra_candidates(
    cands: Candidates, context: ScenarioContext, scene: Scene, out: BeTopOutputs, config: CandidatesConfig, agent_xy: Tensor, size: Tensor, radius
) -> Candidates:
    """The network's plans with the braked and centreline candidates the config asks for.

    :param cands: the network's plans (:func:`network_candidates`).
    :param agent_xy: [1, A, M, T, 3] predictions. :param size: [1, A, 2] agent sizes.
    :param radius: phi's cut-off (``cost.repulsive_radius``).
    :return: the candidates, the network's first.
    """
    raw, n = out.raw, cands.num_network
    tb = raw["trunk"].shape[2]
    worlds, confidences, trunks = [cands.world], [cands.confidence], []  # trunks: [E, t_b, 3] ego frame
    braked_sources, fits = cands.braked_sources, cands.centreline_fits
    # each source picks from the network's plans alone, most confident first
    ranked = torch.argsort(cands.confidence[0, :n], descending=True, stable=True)  # [K]
    if config.braked > 0:
        top = ranked[: config.braked]  # [E]
        paths = raw["plan"][0, top].double().numpy()[..., POSE]  # [E, T, 3] ego frame
        braked = braked_along_path(paths, float(scene.ego_state[EgoIndex.VX]), config.brake_decel, DT)  # [E, T, 3]
        worlds.append(to_global_poses(braked, out.ego_pose))
        confidences.append(cands.confidence[:, top])
        trunks.append(braked[:, :tb])
        braked_sources = top.numpy()
    if config.centreline > 0:
        top = ranked[: config.centreline]  # [E]
        lined, fits = along_route(context, scene, cands.world[top.numpy()])  # [E, T, 3] world, [E]
        worlds.append(lined)
        confidences.append(cands.confidence[:, top])
        trunks.append(to_local_poses(lined, out.ego_pose)[:, :tb])
    if not trunks:
        return cands
    # one clearance computation for every extra trunk (each row's cost is its own)
    trunk = torch.as_tensor(np.concatenate(trunks)[None], dtype=agent_xy.dtype)  # [1, E, t_b, 3]
    extra = trunk_cost(trunk, out, agent_xy, size, radius, cands.cost.dtype)  # [1, E]
    return Candidates(np.concatenate(worlds, 0), torch.cat(confidences, 1), torch.cat([cands.cost, extra], 1), n, braked_sources, fits)


def along_route(context: ScenarioContext, scene: Scene, plans: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """:param plans: [E, T, 3] world poses.
    :return: ([E, T, 3] their travelled distances along the route's centreline, [E] whether it holds them)."""
    ego = scene.ego_state
    start = np.broadcast_to(ego[None, None, : EgoIndex.Y + 1], (len(plans), 1, 2))
    lengths = np.linalg.norm(np.diff(np.concatenate([start, plans[..., :2]], 1), axis=1), axis=-1).sum(-1)  # [E]
    return along_centreline(plans, ego[: EgoIndex.HEADING + 1], context.centreline(ego, float(lengths.max())))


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
