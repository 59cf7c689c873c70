"""The PDM scorer: nuPlan's closed-loop metrics re-implemented over a batch of simulated proposals.

Behaviour follows tuplan_garage's ``scoring/pdm_scorer.py`` (and navsim's copy of it,
``navsim/planning/simulation/planner/pdm_planner/scoring/pdm_scorer.py``):

- ego areas per proposal and step: *multiple lanes* (corners in more than one lane polygon and no
  polygon holding all four), *non-drivable* (a corner off the drivable area), *oncoming* (the
  centre in no on-route lane), and the rear axle *in an intersection* (our map has no
  intersection layer: lane connectors stand in for it, as in ``metrics/route.py``);
- multipliers: no at-fault collision (1; 0 for vehicles, pedestrians, bicycles; 0.5 for static
  objects), drivable area compliance (0 when any step is non-drivable), driving direction
  compliance (progress in oncoming lanes < 2 m -> 1, < 6 m -> 0.5, else 0);
- weighted: progress 5, TTC 5, comfort 2 (tuplan_garage's ``WEIGHTED_METRICS_WEIGHTS``); progress
  is the centre's advance along the centreline, normalised by the best proposal's (after the
  multipliers) when that exceeds the progress threshold (0.1 m), else 1 for all proposals with
  non-zero multipliers; TTC is 0 when ego's box, projected 0 / 0.3 / 0.6 / 0.9 s ahead at its
  speed and heading, meets an object (ahead, or not behind while ego is in multiple lanes /
  off-road / in an intersection); comfort is nuPlan's six bounds on the proposal's states;
- collision classes and at-fault rule are nuPlan's (stopped ego, stopped track, active rear,
  active front, active lateral; at fault: front, stopped track, lateral while in multiple lanes or
  off-road), checked at the first step a proposal meets each object: an object first met without
  fault (e.g. it runs into ego from behind) is ignored afterwards, as tuplan_garage does.

tuplan_garage has no "making progress" multiplier; neither do we. The version knobs navsim v1.1
introduced (driving direction as a weight-0 weighted metric instead of a multiplier, a 5 m
progress threshold, a 1 s sliding window for driving direction) are config fields here; see
``betop_planner/evaluation/pdm_score.py``.

Everything is batched over proposals x steps x objects (separating-axis box tests); only the
lane-containment tests loop, once per nearby lane polygon.
:func:`classify_collisions`, :func:`ego_areas` and :func:`batched_comfort` are written so that
the closed-loop metrics could reuse them.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Optional, Sequence, Tuple, cast

import numpy as np
import shapely
from scipy.signal import savgol_filter

from betop_planner.common.geometry import box_corners, project_points, unwrap_heading
from betop_planner.common.state import AgentType, EgoIndex
from betop_planner.common.vehicle import PACIFICA, VehicleParameters, rear_axle_to_center
from betop_planner.maps.map_model import MapError, RoadMap
from betop_planner.metrics.collisions import BEHIND_ANGLE_DEG, STOPPED_SPEED_THRESHOLD, CollisionType
from betop_planner.metrics.comfort import (
    ACCEL_ORDER,
    ACCEL_WINDOW,
    JERK_ORDER,
    JERK_WINDOW,
    YAW_ACCEL_ORDER,
    YAW_RATE_ORDER,
    YAW_WINDOW,
    ComfortConfig,
)
from betop_planner.metrics.samples import boxes_intersect, relative_angle
from betop_planner.metrics.ttc import AHEAD_ANGLE_DEG

AGENT_TYPES = (int(AgentType.VEHICLE), int(AgentType.PEDESTRIAN), int(AgentType.BICYCLE))  # nuPlan AGENT_TYPES
# relative margin of the squared-distance prefilter of box pairs: far above float64 rounding, so
# the pairs it drops are ones the exact bounding-circle test drops too
NEAR_MARGIN = 1e-6
# What counts as drivable for DAC: nuPlan's drivable surface (its metric; roadblocks, connectors and
# generic drivable areas) or only the lane / lane-connector polygons (tuplan_garage's PDM scorer)
DRIVABLE_SURFACE = "surface"
DRIVABLE_LANES = "lanes"
# Savitzky-Golay windows of the comfort signals: nuPlan's metric (accelerations 8, jerks 15) or
# tuplan_garage's scorer (accelerations and jerks over the whole horizon; the jerks' input accelerations 8)
COMFORT_WINDOWS_NUPLAN = "nuplan"
COMFORT_WINDOWS_TUPLAN = "tuplan_garage"


class ScorerInputError(ValueError):
    """Proposals or observation cannot be scored (shapes, horizon)."""


@dataclass(frozen=True)
class PDMScorerConfig:
    """Weights and thresholds of the PDM scorer (defaults: tuplan_garage's PDM-Closed).

    :param progress_weight: weight of ego progress.
    :param ttc_weight: weight of time to collision.
    :param comfort_weight: weight of comfort.
    :param driving_direction_weight: weight of driving direction when it is not a multiplier.
    :param driving_direction_multiplier: driving direction compliance multiplies the score (v1.0)
        instead of entering the weighted mean (navsim v1.1, weight 0).
    :param driving_direction_horizon_s: None: sum the oncoming progress over each contiguous
        stretch in oncoming lanes (tuplan_garage); a number: over a sliding window of that many
        seconds (navsim's ``driving_direction_horizon``).
    :param driving_direction_compliance_threshold: [m] below: compliant.
    :param driving_direction_violation_threshold: [m] below: 0.5, else 0.
    :param progress_distance_threshold: [m] best progress below which progress is not normalised.
    :param ttc_stopped_speed: [m/s] ego slower than this cannot cause a TTC violation.
    :param ttc_offsets_steps: projection offsets of the TTC check, in steps.
    :param object_collision_score: multiplier of an at-fault collision with a static object.
    :param lane_search_radius: [m] lanes within this distance of ego take part in area tests.
    :param comfort: nuPlan's comfort bounds.
    :param drivable_area: ``DRIVABLE_SURFACE`` (nuPlan's metric) or ``DRIVABLE_LANES`` (tuplan_garage).
    :param comfort_windows: ``COMFORT_WINDOWS_NUPLAN`` or ``COMFORT_WINDOWS_TUPLAN`` (see the constants).
    """

    progress_weight: float = 5.0
    ttc_weight: float = 5.0
    comfort_weight: float = 2.0
    driving_direction_weight: float = 0.0
    driving_direction_multiplier: bool = True
    driving_direction_horizon_s: Optional[float] = None
    driving_direction_compliance_threshold: float = 2.0
    driving_direction_violation_threshold: float = 6.0
    progress_distance_threshold: float = 0.1
    ttc_stopped_speed: float = 5e-3
    ttc_offsets_steps: Tuple[int, ...] = (0, 3, 6, 9)
    object_collision_score: float = 0.5
    lane_search_radius: float = 80.0
    comfort: ComfortConfig = ComfortConfig()
    drivable_area: str = DRIVABLE_SURFACE
    comfort_windows: str = COMFORT_WINDOWS_NUPLAN

    def __post_init__(self) -> None:
        if self.drivable_area not in (DRIVABLE_SURFACE, DRIVABLE_LANES):
            raise ValueError(f"drivable_area must be {DRIVABLE_SURFACE!r} or {DRIVABLE_LANES!r}, got {self.drivable_area!r}")
        if self.comfort_windows not in (COMFORT_WINDOWS_NUPLAN, COMFORT_WINDOWS_TUPLAN):
            raise ValueError(f"comfort_windows must be {COMFORT_WINDOWS_NUPLAN!r} or {COMFORT_WINDOWS_TUPLAN!r}, got {self.comfort_windows!r}")
        for name in ("progress_weight", "ttc_weight", "comfort_weight", "driving_direction_weight", "progress_distance_threshold"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"PDM scorer config '{name}' must be a non-negative number, got {value!r}")
        if self.driving_direction_horizon_s is not None and not self.driving_direction_horizon_s > 0:
            raise ValueError(f"driving_direction_horizon_s must be positive or None, got {self.driving_direction_horizon_s!r}")
        if any(int(k) != k or k < 0 for k in self.ttc_offsets_steps):
            raise ValueError(f"ttc_offsets_steps must be non-negative integers, got {self.ttc_offsets_steps!r}")

    @property
    def weight_sum(self) -> float:
        """:return: sum of the weights of the weighted mean."""
        ddc = 0.0 if self.driving_direction_multiplier else self.driving_direction_weight
        return self.progress_weight + self.ttc_weight + self.comfort_weight + ddc


@dataclass(frozen=True)
class PDMScores:
    """Scores of B proposals.

    :param score: [B] final scores.
    :param no_collision: [B] no at-fault collision multiplier (NC).
    :param drivable_area: [B] drivable area compliance (DAC).
    :param driving_direction: [B] driving direction compliance (DDC).
    :param progress: [B] normalised ego progress (EP).
    :param progress_raw: [B] [m] progress along the centreline.
    :param ttc: [B] time-to-collision within bound (TTC).
    :param comfort: [B] comfort (C).
    :param multiplier: [B] product of the multiplicative metrics.
    :param collision_time_s: [B] [s] first at-fault collision (inf: none).
    :param ttc_time_s: [B] [s] first TTC violation (inf: none).
    :param offroad_steps: [B, T+1] the footprint leaves the drivable area at that state (DAC's input).
    """

    score: np.ndarray
    no_collision: np.ndarray
    drivable_area: np.ndarray
    driving_direction: np.ndarray
    progress: np.ndarray
    progress_raw: np.ndarray
    ttc: np.ndarray
    comfort: np.ndarray
    multiplier: np.ndarray
    collision_time_s: np.ndarray
    ttc_time_s: np.ndarray
    offroad_steps: np.ndarray

    @property
    def best(self) -> int:
        """:return: index of the best proposal (first on ties, as ``np.argmax``)."""
        return int(np.argmax(self.score))


# ---------------------------------------------------------------------------------------- primitives
def ego_footprints(states: np.ndarray, vehicle: VehicleParameters = PACIFICA) -> Tuple[np.ndarray, np.ndarray]:
    """Box centres and corners of ego along batched states.

    :param states: [..., EgoIndex.SIZE] rear-axle states.
    :param vehicle: ego geometry.
    :return: ([..., 3] centre poses, [..., 4, 2] corners FL, RL, RR, FR).
    """
    center = rear_axle_to_center(states[..., : EgoIndex.HEADING + 1], vehicle)
    return center, box_corners(center, vehicle.length, vehicle.width)


def classify_collisions(
    ego_states: np.ndarray,
    ego_centers: np.ndarray,
    obj_poses: np.ndarray,
    obj_sizes: np.ndarray,
    obj_speeds: np.ndarray,
    obj_static: np.ndarray,
    vehicle: VehicleParameters = PACIFICA,
) -> np.ndarray:
    """nuPlan's collision type of (ego, object) pairs that intersect, batched.

    :param ego_states: [P, EgoIndex.SIZE] ego rear-axle states.
    :param ego_centers: [P, 3] ego box-centre poses.
    :param obj_poses: [P, 3] object box-centre poses.
    :param obj_sizes: [P, 2] object (length, width).
    :param obj_speeds: [P] object speeds.
    :param obj_static: [P] static objects.
    :param vehicle: ego geometry.
    :return: [P] CollisionType values.
    """
    ego_speed = np.hypot(ego_states[:, EgoIndex.VX], ego_states[:, EgoIndex.VY])
    rear = ego_states[:, : EgoIndex.HEADING + 1]
    behind = relative_angle(rear, obj_poses[:, :2]) > np.deg2rad(BEHIND_ANGLE_DEG)
    # ego's front edge as a zero-length box: the separating-axis test then checks the segment
    front = ego_centers.copy()
    front[:, 0] += 0.5 * vehicle.length * np.cos(ego_centers[:, 2])
    front[:, 1] += 0.5 * vehicle.length * np.sin(ego_centers[:, 2])
    front_hit = boxes_intersect(front, 0.0, vehicle.width, obj_poses, obj_sizes[:, 0], obj_sizes[:, 1])
    out = np.full(len(ego_states), int(CollisionType.ACTIVE_LATERAL_COLLISION), dtype=np.int64)
    out[front_hit] = int(CollisionType.ACTIVE_FRONT_COLLISION)
    out[behind] = int(CollisionType.ACTIVE_REAR_COLLISION)
    out[obj_static | (obj_speeds <= STOPPED_SPEED_THRESHOLD)] = int(CollisionType.STOPPED_TRACK_COLLISION)
    out[ego_speed <= STOPPED_SPEED_THRESHOLD] = int(CollisionType.STOPPED_EGO_COLLISION)
    return out


def _in_polygon(polygon: shapely.Polygon, points: np.ndarray) -> np.ndarray:
    """:param polygon: a (prepared) polygon. :param points: [..., 2]. :return: [...] inside (GEOS ``contains``)."""
    x, y = points[..., 0], points[..., 1]
    x0, y0, x1, y1 = polygon.bounds
    # a point outside the polygon's bounding box is outside it: the box test is four comparisons,
    # the polygon test a query per point, and most lanes near ego hold only a few of the points
    box = (x >= x0) & (x <= x1) & (y >= y0) & (y <= y1)
    inside = np.zeros(x.shape, dtype=bool)
    if box.any():
        inside[box] = shapely.contains_xy(polygon, x[box], y[box])
    return inside


def ego_areas(
    road_map: RoadMap,
    lane_ids: Sequence[str],
    on_route: np.ndarray,
    corners: np.ndarray,
    centers: np.ndarray,
    rear_axles: np.ndarray,
    lanes_only: bool = False,
) -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Where ego's footprint lies, per sample (tuplan_garage's ``EgoAreaIndex``).

    :param road_map: the map.
    :param lane_ids: [L] lanes / connectors to test (those near ego).
    :param on_route: [L] lanes of the route.
    :param corners: [..., 4, 2] footprint corners.
    :param centers: [..., 2] footprint centres.
    :param rear_axles: [..., 2] rear-axle points.
    :param lanes_only: a corner is drivable only inside one of the lanes (tuplan_garage's rule),
        not anywhere on the drivable surface.
    :return: [...] bool each: (in multiple lanes, non-drivable, oncoming traffic, rear axle in an intersection).
    """
    shape = centers.shape[:-1]
    on_route = np.asarray(on_route, dtype=bool)
    corners_in = np.zeros((len(lane_ids),) + shape + (4,), dtype=bool)  # [L, ..., 4]
    center_in_route = np.zeros(shape, dtype=bool)  # the centre inside some on-route lane
    rear_in_connector = np.zeros(shape, dtype=bool)
    interior = np.zeros(len(lane_ids), dtype=bool)  # lanes inside the drivable area's interior
    for i, lid in enumerate(lane_ids):
        lane = road_map.lane(lid)
        shapely.prepare(lane.polygon)  # caches an index inside the geometry; the polygon is unchanged
        corners_in[i] = _in_polygon(lane.polygon, corners)
        if corners_in[i].any() and not lanes_only:
            # asked only of lanes that hold a corner: the first answer per lane costs a polygon test
            interior[i] = road_map.lane_in_drivable_interior(lid)
        # the centre counts in on-route lanes only and the rear axle in connectors only: the
        # other lanes' tests of these points would be computed and never read
        if on_route[i]:
            center_in_route |= _in_polygon(lane.polygon, centers)
        if lane.is_connector:
            rear_in_connector |= _in_polygon(lane.polygon, rear_axles)
    any_corner = corners_in.any(-1)  # [L, ...]
    multiple = (any_corner.sum(0) > 1) & ~(corners_in.all(-1).any(0))
    none = np.zeros(shape + (4,), dtype=bool)
    if lanes_only:  # tuplan_garage's rule: a corner is drivable inside any of the lanes near ego
        drivable = cast(np.ndarray, corners_in.any(0)) if len(lane_ids) else none
    else:
        # a corner inside a lane that lies in the drivable area's interior is on the drivable area:
        # only the other corners need the (large) drivable polygon's test; the answers are the same
        # (cast: reductions over one axis of [L, ..., k] arrays are arrays; the stubs say scalar-or-array)
        drivable = cast(np.ndarray, corners_in[interior].any(0)) if interior.any() else none  # [..., 4]
        rest = ~drivable
        if rest.any():
            drivable[rest] = road_map.is_in_drivable_area(corners[rest])
    non_drivable = ~cast(np.ndarray, drivable.all(-1))
    oncoming = ~center_in_route if len(lane_ids) else np.ones(shape, dtype=bool)
    return multiple, non_drivable, oncoming, rear_in_connector


@functools.lru_cache(maxsize=32)
def _savgol_operator(length: int, window: int, order: int, deriv: int, delta: float) -> np.ndarray:
    """``savgol_filter`` (mode "interp", as nuPlan) is linear in its input: its [T, T] matrix, built once.

    :return: [T, T] operator ``A`` with ``savgol_filter(x) == x @ A`` for rows x of length T.
    """
    eye = np.eye(length)
    return savgol_filter(eye, polyorder=order, window_length=window, deriv=deriv, delta=delta, axis=-1)


def batched_comfort(states: np.ndarray, dt: float, config: ComfortConfig = ComfortConfig(), windows: str = COMFORT_WINDOWS_NUPLAN) -> np.ndarray:
    """nuPlan's six comfort bounds over batched state sequences (PDM's ``ego_is_comfortable``).

    Accelerations are the rear-axle ones of the states, as PDM reads them (nuPlan's metric adds
    the rigid-body shift to the centre).

    :param states: [B, T, EgoIndex.SIZE] states at step dt.
    :param dt: [s] step.
    :param config: bounds.
    :param windows: ``COMFORT_WINDOWS_NUPLAN`` or ``COMFORT_WINDOWS_TUPLAN``.
    :return: [B] True where every signal stays within its bounds.
    """
    t = states.shape[1]
    if t <= max(ACCEL_ORDER, JERK_ORDER, YAW_ACCEL_ORDER):
        raise ScorerInputError(f"comfort needs more than {YAW_ACCEL_ORDER} states, got {t}")

    def smooth(x: np.ndarray) -> np.ndarray:
        return x @ _savgol_operator(t, min(ACCEL_WINDOW, t), ACCEL_ORDER, 0, float(dt))

    def derivative(x: np.ndarray, window: int, order: int, deriv: int) -> np.ndarray:
        return x @ _savgol_operator(t, min(window, t), order, deriv, float(dt))

    ax, ay = states[..., EgoIndex.AX], states[..., EgoIndex.AY]
    lon, lat, mag = smooth(ax), smooth(ay), smooth(np.hypot(ax, ay))
    heading = unwrap_heading(states[..., EgoIndex.HEADING], axis=-1)
    lon_checked, lat_checked, jerk_window = lon, lat, JERK_WINDOW
    if windows == COMFORT_WINDOWS_TUPLAN:
        lon_checked, lat_checked = derivative(ax, t, ACCEL_ORDER, 0), derivative(ay, t, ACCEL_ORDER, 0)
        jerk_window = t
    checks = (
        (lon_checked > config.min_lon_accel) & (lon_checked < config.max_lon_accel),
        np.abs(lat_checked) < config.max_abs_lat_accel,
        np.abs(derivative(mag, jerk_window, JERK_ORDER, 1)) < config.max_abs_mag_jerk,
        np.abs(derivative(lon, jerk_window, JERK_ORDER, 1)) < config.max_abs_lon_jerk,
        np.abs(derivative(heading, YAW_WINDOW, YAW_RATE_ORDER, 1)) < config.max_abs_yaw_rate,
        np.abs(derivative(heading, YAW_WINDOW, YAW_ACCEL_ORDER, 2)) < config.max_abs_yaw_accel,
    )
    return np.all(np.stack([c.all(-1) for c in checks], 0), axis=0)


def direction_compliance(oncoming_progress: np.ndarray, oncoming: np.ndarray, dt: float, config: PDMScorerConfig) -> np.ndarray:
    """Driving direction compliance from per-step progress in oncoming lanes.

    :param oncoming_progress: [B, T] distance the centre moved during each step (0 at step 0).
    :param oncoming: [B, T] centre outside every on-route lane.
    :param dt: [s] step.
    :param config: thresholds and window.
    :return: [B] 1, 0.5 or 0.
    """
    prog = np.where(oncoming, oncoming_progress, 0.0)
    b, t = prog.shape
    csum = np.concatenate([np.zeros((b, 1)), np.cumsum(prog, axis=1)], axis=1)  # [B, T+1]
    idx = np.arange(t)
    if config.driving_direction_horizon_s is None:
        # sum since the last step outside oncoming lanes: the stretch's running total
        last_out = np.maximum.accumulate(np.where(~oncoming, idx[None], -1), axis=1)  # [B, T]
        start = last_out + 1
    else:
        n = int(config.driving_direction_horizon_s / dt)
        start = np.broadcast_to(np.maximum(0, idx - n)[None], (b, t))
    worst = (csum[:, 1:] - np.take_along_axis(csum, start, axis=1)).max(axis=1)
    return np.where(
        worst < config.driving_direction_compliance_threshold,
        1.0,
        np.where(worst < config.driving_direction_violation_threshold, 0.5, 0.0),
    )


def boxes_hit(
    pose_a: np.ndarray, length_a: float, width_a: float, pose_b: np.ndarray, length_b: np.ndarray, width_b: np.ndarray, mask: np.ndarray
) -> np.ndarray:
    """Box intersection over a broadcast grid of pairs, testing only pairs close enough to touch.

    :param pose_a: [..., 3] first boxes (one size), broadcast against pose_b.
    :param length_a: [m]. :param width_a: [m].
    :param pose_b: [..., 3] second boxes; the last batch axis indexes objects.
    :param length_b: [M] lengths. :param width_b: [M] widths.
    :param mask: [...] pairs that may count (broadcast shape).
    :return: [...] bool, True where the boxes intersect and the pair is in the mask.
    """
    dx = pose_a[..., 0] - pose_b[..., 0]  # [...]
    dy = pose_a[..., 1] - pose_b[..., 1]
    # bounding circles: pairs farther apart than the sum of half diagonals cannot touch
    reach = 0.5 * np.hypot(length_a, width_a) + 0.5 * np.hypot(length_b, width_b)  # [M]
    # squared distances first, with a margin that keeps every pair the exact test below keeps:
    # hypot over the whole grid cost more than everything else here, and few pairs are near
    near = dx * dx + dy * dy <= np.square(reach * (1.0 + NEAR_MARGIN))
    near &= mask
    hit = np.zeros(near.shape, dtype=bool)
    idx = np.nonzero(near)
    if len(idx[0]):
        shape = near.shape
        keep = np.hypot(dx[idx], dy[idx]) <= np.broadcast_to(reach, shape)[idx]  # the circles' test as before
        idx = tuple(i[keep] for i in idx)
        pa = np.broadcast_to(pose_a, shape + (3,))[idx]
        pb = np.broadcast_to(pose_b, shape + (3,))[idx]
        lb = np.broadcast_to(length_b, shape)[idx]
        wb = np.broadcast_to(width_b, shape)[idx]
        hit[idx] = boxes_intersect(pa, length_a, width_a, pb, lb, wb)
    return hit


def _first_hits(hit: np.ndarray) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:param hit: [B, S, M]. :return: indices (b, s, m) of the first s with a hit per (b, m)."""
    has = hit.any(axis=1)  # [B, M]
    first = np.argmax(hit, axis=1)  # [B, M]
    b, m = np.nonzero(has)
    return b, first[b, m], m


# ---------------------------------------------------------------------------------------- scorer
class PDMScorer:
    """Scores simulated proposals of one scene.

    :param road_map: the map.
    :param route_roadblock_ids: ego's route (defines on-route lanes).
    :param config: weights and thresholds.
    :param vehicle: ego geometry.
    """

    def __init__(
        self,
        road_map: RoadMap,
        route_roadblock_ids: Sequence[str],
        config: PDMScorerConfig = PDMScorerConfig(),
        vehicle: VehicleParameters = PACIFICA,
    ) -> None:
        if not route_roadblock_ids:
            raise MapError("PDM scorer needs a non-empty route")
        self._map = road_map
        self._route_lanes = {lid for rb in route_roadblock_ids for lid in road_map.roadblock(rb).lane_ids}
        self.config = config
        self.vehicle = vehicle

    def score(self, states: np.ndarray, observation, centerline: np.ndarray, dt: float) -> PDMScores:
        """Score B simulated proposals.

        :param states: [B, T+1, EgoIndex.SIZE] simulated rear-axle states (index 0 = present).
        :param observation: :class:`~betop_planner.planners.pdm.observation.PDMObservation` covering
            the horizon (steps past its end hold its last step).
        :param centerline: [P, 2] route centreline (progress reference).
        :param dt: [s] step of the states and the observation.
        :return: the scores.
        """
        cfg, veh = self.config, self.vehicle
        states = np.asarray(states, dtype=np.float64)
        if states.ndim != 3 or states.shape[2] != EgoIndex.SIZE or states.shape[1] < 2:
            raise ScorerInputError(f"proposal states must be [B, T+1>=2, {int(EgoIndex.SIZE)}], got {states.shape}")
        if not np.isfinite(states).all():
            raise ScorerInputError("proposal states hold non-finite values")
        if abs(observation.dt - dt) > 1e-9:
            raise ScorerInputError(f"observation step {observation.dt} differs from the proposals' {dt}")
        b, t1, _ = states.shape
        center, corners = ego_footprints(states, veh)  # [B, T, 3], [B, T, 4, 2]

        # ego areas, with lanes near the present pose
        reach = float(np.linalg.norm(corners - center[0, 0, :2], axis=-1).max()) + 1.0
        lanes = self._map.lanes_in_radius(center[0, 0, :2], min(reach, cfg.lane_search_radius))
        lane_ids = [ln.id for ln in lanes]
        on_route = np.array([lid in self._route_lanes for lid in lane_ids], dtype=bool)
        multiple, non_drivable, oncoming, in_junction = ego_areas(
            self._map, lane_ids, on_route, corners, center[..., :2], states[..., :2], cfg.drivable_area == DRIVABLE_LANES
        )
        lane_or_offroad = multiple | non_drivable  # [B, T]

        # occupancy over the horizon (+ TTC look-ahead), holding the last forecast step
        steps = np.minimum(np.arange(t1 + max(cfg.ttc_offsets_steps, default=0)), observation.num_steps)
        obj_poses = observation.poses[:, steps]  # [M, S, 3]
        active = observation.active[:, steps]  # [M, S]
        size_l, size_w = observation.sizes[:, 0], observation.sizes[:, 1]
        m = observation.num_objects

        # 1. no at-fault collision
        no_collision = np.ones(b)
        collision_time = np.full(b, np.inf)
        if m:
            hit = boxes_hit(
                center[:, :, None],
                veh.length,
                veh.width,
                obj_poses[:, :t1].transpose(1, 0, 2)[None],
                size_l,
                size_w,
                active[:, :t1].T[None],
            )  # [B, T, M]
            pb, pt, pm = _first_hits(hit)
            if len(pb):
                ctype = classify_collisions(
                    states[pb, pt],
                    center[pb, pt],
                    obj_poses[pm, pt],
                    observation.sizes[pm],
                    observation.speeds[pm, steps[pt]],
                    observation.is_static[pm],
                    veh,
                )
                at_fault = np.isin(ctype, (int(CollisionType.ACTIVE_FRONT_COLLISION), int(CollisionType.STOPPED_TRACK_COLLISION)))
                at_fault |= (ctype == int(CollisionType.ACTIVE_LATERAL_COLLISION)) & lane_or_offroad[pb, pt]
                value = np.where(np.isin(observation.types[pm], AGENT_TYPES), 0.0, cfg.object_collision_score)
                np.minimum.at(no_collision, pb[at_fault], value[at_fault])
                np.minimum.at(collision_time, pb[at_fault], pt[at_fault] * dt)

        # 2. drivable area, driving direction
        drivable = np.where(non_drivable.any(axis=1), 0.0, 1.0)
        moved = np.zeros((b, t1))
        moved[:, 1:] = np.linalg.norm(np.diff(center[..., :2], axis=1), axis=-1)
        direction = direction_compliance(moved, oncoming, dt, cfg)

        # 3. TTC: ego's box moved along its heading at its speed, against the objects then
        speed = np.hypot(states[..., EgoIndex.VX], states[..., EgoIndex.VY])  # [B, T]
        ttc = np.ones(b)
        ttc_time = np.full(b, np.inf)
        offsets = np.asarray(cfg.ttc_offsets_steps, dtype=np.int64)  # [K]
        if m and len(offsets):
            shift = (speed[..., None] * offsets * dt)[..., None] * np.stack(
                [np.cos(states[..., EgoIndex.HEADING]), np.sin(states[..., EgoIndex.HEADING])], -1
            )[:, :, None]  # [B, T, K, 2]
            proj = np.broadcast_to(center[:, :, None], (b, t1, len(offsets), 3)).copy()
            proj[..., :2] += shift
            future = np.arange(t1)[:, None] + offsets[None]  # [T, K]
            valid = active[:, future].transpose(1, 2, 0)[None] & (speed >= cfg.ttc_stopped_speed)[:, :, None, None]
            hit = boxes_hit(
                proj[:, :, :, None],
                veh.length,
                veh.width,
                obj_poses[:, future].transpose(1, 2, 0, 3)[None],
                size_l,
                size_w,
                valid,
            )  # [B, T, K, M]
            pb, pf, pm = _first_hits(hit.reshape(b, t1 * len(offsets), m))
            if len(pb):
                pt, pk = np.divmod(pf, len(offsets))
                angle = relative_angle(states[pb, pt, : EgoIndex.HEADING + 1], obj_poses[pm, future[pt, pk], :2])
                ahead = angle < np.deg2rad(AHEAD_ANGLE_DEG)
                not_behind = ~(angle > np.deg2rad(BEHIND_ANGLE_DEG))
                violation = ahead | ((lane_or_offroad[pb, pt] | in_junction[pb, pt]) & not_behind)
                ttc[pb[violation]] = 0.0
                np.minimum.at(ttc_time, pb[violation], pt[violation] * dt)

        # 4. progress along the centreline, comfort
        s_ends, _, _ = project_points(centerline, center[:, [0, -1], :2])  # [B, 2]
        progress_raw = np.maximum(s_ends[:, 1] - s_ends[:, 0], 0.0)
        comfort = batched_comfort(states, dt, cfg.comfort, cfg.comfort_windows).astype(np.float64)

        return self._aggregate(no_collision, drivable, direction, progress_raw, ttc, comfort, collision_time, ttc_time, non_drivable)

    def _aggregate(
        self,
        no_collision: np.ndarray,
        drivable: np.ndarray,
        direction: np.ndarray,
        progress_raw: np.ndarray,
        ttc: np.ndarray,
        comfort: np.ndarray,
        collision_time: np.ndarray,
        ttc_time: np.ndarray,
        offroad_steps: np.ndarray,
    ) -> PDMScores:
        cfg = self.config
        multiplier = no_collision * drivable * (direction if cfg.driving_direction_multiplier else 1.0)
        progress = aggregate_progress(progress_raw, multiplier, cfg.progress_distance_threshold)
        weighted = cfg.progress_weight * progress + cfg.ttc_weight * ttc + cfg.comfort_weight * comfort
        if not cfg.driving_direction_multiplier:
            weighted = weighted + cfg.driving_direction_weight * direction
        score = multiplier * weighted / cfg.weight_sum
        return PDMScores(
            score=score,
            no_collision=no_collision,
            drivable_area=drivable,
            driving_direction=direction,
            progress=progress,
            progress_raw=progress_raw,
            ttc=ttc,
            comfort=comfort,
            multiplier=multiplier,
            collision_time_s=collision_time,
            ttc_time_s=ttc_time,
            offroad_steps=offroad_steps,
        )


def aggregate_progress(progress_raw: np.ndarray, multiplier: np.ndarray, threshold: float) -> np.ndarray:
    """PDM's progress normalisation.

    :param progress_raw: [B] [m] progress of each proposal.
    :param multiplier: [B] product of its multiplicative metrics.
    :param threshold: [m] the best (multiplied) progress must exceed this to normalise by it.
    :return: [B] progress in [0, 1]: raw x multiplier / best; below the threshold 1 (0 where the multiplier is 0).
    """
    raw = progress_raw * multiplier
    best = float(raw.max()) if len(raw) else 0.0
    if best > threshold:
        return raw / best
    return np.where(multiplier == 0.0, 0.0, 1.0)
