"""``no_ego_at_fault_collisions``: nuPlan's at-fault collision score.

Source: ``nuplan/planning/metrics/evaluation_metrics/common/no_ego_at_fault_collisions.py``
(``_get_collision_type``, ``find_new_collisions``, ``classify_at_fault_collisions``,
``EgoAtFaultCollisionStatistics.compute_score``), ``nuplan/planning/metrics/utils/collision_utils.py``
(types, ``ego_delta_v_collision``), ``nuplan/planning/simulation/observation/idm/utils.py``
(``is_agent_behind``, ``is_track_stopped``) and the thresholds of
``script/config/common/simulation_metric/high_level/no_ego_at_fault_collisions_statistics.yaml``.

Rules:

- a collision is the first sample at which ego's footprint intersects a track's box; each track
  collides at most once per scenario;
- type: ego speed <= 0.05 m/s -> stopped-ego; else a static object or a track at <= 0.05 m/s ->
  stopped-track; else the track centre more than 150 deg off ego's heading (seen from the rear
  axle) -> active-rear; else ego's front edge (FL-FR) touching the track -> active-front; else
  active-lateral;
- at fault: active-front and stopped-track always; active-lateral only when ego's corners are not
  all in common or connected lanes (lane change, off-road);
- score: 1 without at-fault collisions, else the product over VRUs (pedestrians, bicycles),
  vehicles and objects of ``max(0, 1 - n / (threshold + 1))`` with thresholds 0 / 0 / 1, so one
  object collision gives 0.5 and any VRU or vehicle one gives 0.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum
from typing import List

import numpy as np
import shapely

from betop_planner.common.geometry import box_corners
from betop_planner.common.state import AgentType
from betop_planner.metrics.samples import AgentSamples, EgoSamples, boxes_intersect, relative_angle

STOPPED_SPEED_THRESHOLD = 5e-2  # [m/s] collision_utils / idm utils stopped threshold
BEHIND_ANGLE_DEG = 150.0  # is_agent_behind tolerance
EGO_MASS = 2000.0  # [kg] ego_delta_v_collision
AGENT_MASS = 2000.0


class CollisionType(IntEnum):
    """nuPlan's ``CollisionType``."""

    STOPPED_EGO_COLLISION = 0
    STOPPED_TRACK_COLLISION = 1
    ACTIVE_FRONT_COLLISION = 2
    ACTIVE_REAR_COLLISION = 3
    ACTIVE_LATERAL_COLLISION = 4


@dataclass(frozen=True)
class CollisionConfig:
    """Allowed at-fault collisions per category before the score reaches 0.

    :param max_violation_threshold_vru: pedestrians and bicycles.
    :param max_violation_threshold_vehicle: vehicles.
    :param max_violation_threshold_object: static objects.
    """

    max_violation_threshold_vru: int = 0
    max_violation_threshold_vehicle: int = 0
    max_violation_threshold_object: int = 1


@dataclass(frozen=True)
class Collision:
    """One collision.

    :param sample: sample index at which it starts.
    :param agent: index of the track.
    :param agent_id: track id.
    :param agent_type: AgentType value.
    :param collision_type: its CollisionType.
    :param delta_v: [m/s] ego delta-v (collision energy).
    :param at_fault: whether nuPlan counts it against ego.
    """

    sample: int
    agent: int
    agent_id: str
    agent_type: int
    collision_type: CollisionType
    delta_v: float
    at_fault: bool


@dataclass(frozen=True)
class CollisionResult:
    """Collisions of a run and the metric score.

    :param collisions: every collision, in time order.
    :param score: no_ego_at_fault_collisions score.
    :param num_at_fault_vru: at-fault collisions with pedestrians / bicycles.
    :param num_at_fault_vehicle: with vehicles.
    :param num_at_fault_object: with static objects.
    """

    collisions: List[Collision]
    score: float
    num_at_fault_vru: int
    num_at_fault_vehicle: int
    num_at_fault_object: int

    @property
    def at_fault_samples(self) -> np.ndarray:
        """:return: sample indices of at-fault collisions (one entry per collision)."""
        return np.array([c.sample for c in self.collisions if c.at_fault], dtype=np.int64)


def overlaps(ego: EgoSamples, agents: AgentSamples) -> np.ndarray:
    """:param ego: ego samples. :param agents: track samples. :return: [N, S] footprint intersects track box (observed only)."""
    hit = boxes_intersect(ego.center[None], ego.length, ego.width, agents.poses, agents.sizes[:, None, 0], agents.sizes[:, None, 1])  # [N, S]
    return hit & agents.valid


def _collision_type(ego: EgoSamples, agents: AgentSamples, t: int, n: int) -> CollisionType:
    if ego.speed[t] <= STOPPED_SPEED_THRESHOLD:
        return CollisionType.STOPPED_EGO_COLLISION
    if agents.is_static[n] or agents.speed[n, t] <= STOPPED_SPEED_THRESHOLD:
        return CollisionType.STOPPED_TRACK_COLLISION
    if relative_angle(ego.rear_axle[t], agents.poses[n, t, :2]) > np.deg2rad(BEHIND_ANGLE_DEG):
        return CollisionType.ACTIVE_REAR_COLLISION
    front_edge = shapely.LineString(ego.corners[t, [0, 3]])
    track = shapely.Polygon(box_corners(agents.poses[n, t], agents.sizes[n, 0], agents.sizes[n, 1]))
    if front_edge.intersects(track):
        return CollisionType.ACTIVE_FRONT_COLLISION
    return CollisionType.ACTIVE_LATERAL_COLLISION


def _delta_v(ego: EgoSamples, agents: AgentSamples, t: int, n: int) -> float:
    v_ego, v_agent = ego.speed[t], agents.speed[n, t]
    dh = ego.rear_axle[t, 2] - agents.poses[n, t, 2]
    energy = np.sqrt(max(v_ego**2 + v_agent**2 - 2.0 * v_ego * v_agent * np.cos(dh), 0.0))
    return float(AGENT_MASS / (AGENT_MASS + EGO_MASS) * energy)


def _category_score(count: int, threshold: int) -> float:
    return max(0.0, 1.0 - count / (threshold + 1))


def find_collisions(
    ego: EgoSamples, agents: AgentSamples, in_common_or_connected: np.ndarray, config: CollisionConfig = CollisionConfig()
) -> CollisionResult:
    """Detect, classify and score collisions.

    :param ego: ego samples.
    :param agents: track samples.
    :param in_common_or_connected: [S] ego's corners in common / connected lanes (lane-change metric).
    :param config: thresholds.
    :return: the collisions and the score.
    """
    hit = overlaps(ego, agents)  # [N, S]
    collided = hit.any(axis=1)
    first = np.argmax(hit, axis=1)  # [N] first overlapping sample
    order = sorted((int(first[n]), int(n)) for n in np.nonzero(collided)[0])
    collisions: List[Collision] = []
    counts = {"vru": 0, "vehicle": 0, "object": 0}
    for t, n in order:
        ctype = _collision_type(ego, agents, t, n)
        at_fault = ctype in (CollisionType.ACTIVE_FRONT_COLLISION, CollisionType.STOPPED_TRACK_COLLISION) or (
            ctype == CollisionType.ACTIVE_LATERAL_COLLISION and not bool(in_common_or_connected[t])
        )
        agent_type = int(agents.types[n])
        collisions.append(Collision(t, n, str(agents.ids[n]), agent_type, ctype, _delta_v(ego, agents, t, n), bool(at_fault)))
        if at_fault:
            if agent_type in (AgentType.PEDESTRIAN, AgentType.BICYCLE):
                counts["vru"] += 1
            elif agent_type == AgentType.VEHICLE:
                counts["vehicle"] += 1
            elif agent_type == AgentType.STATIC:
                counts["object"] += 1
    any_at_fault = any(c.at_fault for c in collisions)
    score = 1.0
    if any_at_fault:
        score = (
            _category_score(counts["vru"], config.max_violation_threshold_vru)
            * _category_score(counts["vehicle"], config.max_violation_threshold_vehicle)
            * _category_score(counts["object"], config.max_violation_threshold_object)
        )
    return CollisionResult(collisions, float(score), counts["vru"], counts["vehicle"], counts["object"])
