"""The feature contract between the feature builder, the cache, the model and the checkpoint.

One sample is a dict of numpy arrays with the keys and shapes below (a batch adds a leading
``B``). Everything is in the ego rear-axle frame at the present step. Agent slot 0 is ego.
Bump :data:`FEATURE_SPEC_VERSION` whenever a key, shape, unit or ordering changes: caches and
checkpoints carry it and refuse to load across versions.

Inputs
  agent_history       [A, H, AGENT_FEATURES]  x, y, cos h, sin h, vx, vy, length, width
  agent_history_mask  [A, H]       bool; ego (slot 0) only has its present step (H-1) valid
  agent_type          [A]          int64, AgentCategory
  agent_mask          [A]          bool, slot holds an agent
  map_points          [P, Q, MAP_POINT_FEATURES]  x, y, cos h, sin h of each point
  map_points_mask     [P, Q]       bool
  map_mask            [P]          bool, slot holds a polyline
  map_type            [P]          int64, PolylineType
  map_on_route        [P]          bool
  map_traffic_light   [P]          int64, TrafficLightStatus (UNKNOWN when none)
  map_speed_limit     [P]          float32 [m/s], 0 when unknown
  map_has_speed_limit [P]          bool
Targets (training only)
  agent_future        [A, F, 3]    x, y, heading
  agent_future_mask   [A, F]       bool
  topo_agent          [A, A]       float32 in {0, 1}, BeTop edge e_ij (row i = the agent whose braid)
  topo_map            [A, P]       float32 in {0, 1}, agent-map topology
Metadata
  ego_pose            [3]          world pose of the frame origin (x, y, heading)
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

FEATURE_SPEC_VERSION = "betop-features-v1"

AGENT_FEATURES = 8
MAP_POINT_FEATURES = 4
TARGET_FEATURES = 3


class AgentCategory(IntEnum):
    """Agent type ids used by the model's embedding."""

    VEHICLE = 0
    PEDESTRIAN = 1
    BICYCLE = 2
    STATIC = 3
    EGO = 4


class PolylineType(IntEnum):
    """Map polyline type ids used by the model's embedding."""

    LANE = 0
    LANE_CONNECTOR = 1
    CROSSWALK = 2


@dataclass(frozen=True)
class FeatureSpec:
    """Sizes of one sample (paper defaults for the planning variant).

    :param num_agents: A, ego + nearest others.
    :param num_history: H, history steps including the present (2 s at 10 Hz + 1).
    :param num_future: F, future steps (8 s at 10 Hz).
    :param num_polylines: P, map polylines kept.
    :param points_per_polyline: Q, points per polyline.
    :param polyline_length: [m] arc length covered by one polyline segment.
    :param map_radius: [m] radius around ego from which polylines are taken.
    :param agent_radius: [m] radius around ego from which agents are taken.
    """

    num_agents: int = 33
    num_history: int = 21
    num_future: int = 80
    num_polylines: int = 256
    points_per_polyline: int = 20
    polyline_length: float = 20.0
    map_radius: float = 100.0
    agent_radius: float = 100.0
    version: str = FEATURE_SPEC_VERSION
