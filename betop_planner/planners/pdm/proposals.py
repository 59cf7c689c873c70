"""PDM-Closed's proposals: IDM speed profiles along the route centreline and laterally offset copies.

Behaviour follows tuplan_garage (``proposal/pdm_generator.py``, ``batch_idm_policy.py``,
``abstract_pdm_closed_planner.py`` and ``pdm_closed_planner.yaml``):

- the centreline is the route lane path from the lane ego is on (the IDM planner's
  :func:`~betop_planner.maps.route_path.build_route_path`, which searches the route graph);
- paths: the centreline shifted by each lateral offset (-1, 0, +1 m);
- longitudinal policies: IDM with target speed = fraction x speed limit of ego's lane
  (fractions 0.2 .. 1.0; 15 m/s where the lane has none), min gap 1 m, headway 1.5 s,
  accel 1.5 m/s^2, decel 3 m/s^2; 3 paths x 5 policies = 15 proposals;
- leaders: at each step the nearest forecast object ahead whose box overlaps the path's
  ego-wide corridor (re-searched every ``leading_agent_update_steps`` steps, held in between),
  with its speed projected onto the path; a red route connector's stop point and the path's end
  are stopped leaders;
- the proposal poses lie on the path (the first one is ego's projection), so the LQR tracker
  does the lateral convergence.

Where it differs, and why: objects are located on a path by projecting their centres onto the
centreline once and taking the box's extent along / across the local path direction (exact on
straight segments), instead of one shapely corridor query per path and step; the bumper gap
replaces the polygon distance (equal in a lane); the rollout never lets the front bumper pass a
leader's rear (forward Euler can overshoot a stopped leader, as in the IDM planner); the leader
is also searched at the first step (tuplan_garage's first step reuses the zero-initialised one).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, Optional, Sequence, Tuple

import numpy as np

from betop_planner.common.geometry import arc_length, interpolate_polyline, offset_polyline, project_points, wrap_angle
from betop_planner.common.idm import idm_acceleration, idm_step
from betop_planner.common.state import EgoIndex, TrafficLightStatus
from betop_planner.common.vehicle import PACIFICA, VehicleParameters
from betop_planner.maps.map_model import RoadMap
from betop_planner.maps.route_path import RoutePath, build_route_path
from betop_planner.planners.baselines import PlannerConfigError
from betop_planner.planners.idm_planner import IDMPlannerConfig
from betop_planner.planners.pdm.observation import PDMObservation

_WINDOW_BEHIND = 10.0  # [m] centreline kept behind ego for locating objects alongside / just behind
_WINDOW_AHEAD = 10.0  # [m] beyond the farthest reachable station


@dataclass(frozen=True)
class ProposalConfig:
    """Proposal set of PDM-Closed (tuplan_garage's ``pdm_closed_planner.yaml``).

    :param lateral_offsets: [m] signed offsets of the paths from the centreline (left positive).
    :param speed_limit_fractions: target speeds as fractions of the lane speed limit.
    :param fallback_target_velocity: [m/s] speed limit assumed where a lane has none.
    :param min_gap_to_lead_agent: [m] IDM minimum gap.
    :param headway_time: [s] IDM headway.
    :param accel_max: [m/s^2] IDM maximum acceleration.
    :param decel_max: [m/s^2] IDM maximum deceleration (positive).
    :param leading_agent_update_steps: leaders are re-searched every this many steps.
    :param max_route_distance: [m] a route lane farther than this from ego is not ego's lane.
    """

    lateral_offsets: Tuple[float, ...] = (-1.0, 0.0, 1.0)
    speed_limit_fractions: Tuple[float, ...] = (0.2, 0.4, 0.6, 0.8, 1.0)
    fallback_target_velocity: float = 15.0
    min_gap_to_lead_agent: float = 1.0
    headway_time: float = 1.5
    accel_max: float = 1.5
    decel_max: float = 3.0
    leading_agent_update_steps: int = 2
    max_route_distance: float = 10.0

    def __post_init__(self) -> None:
        if not self.lateral_offsets or not self.speed_limit_fractions:
            raise PlannerConfigError("PDM proposals need at least one lateral offset and one speed fraction")
        if any(not (np.isfinite(f) and f > 0) for f in self.speed_limit_fractions):
            raise PlannerConfigError(f"speed_limit_fractions must be positive, got {self.speed_limit_fractions!r}")
        for name in ("fallback_target_velocity", "headway_time", "accel_max", "decel_max", "max_route_distance"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise PlannerConfigError(f"PDM proposal config '{name}' must be positive, got {value!r}")
        if int(self.leading_agent_update_steps) != self.leading_agent_update_steps or self.leading_agent_update_steps < 1:
            raise PlannerConfigError(f"leading_agent_update_steps must be a positive integer, got {self.leading_agent_update_steps!r}")

    @property
    def num_proposals(self) -> int:
        """:return: paths x policies."""
        return len(self.lateral_offsets) * len(self.speed_limit_fractions)


@dataclass(frozen=True)
class ProposalPaths:
    """The centreline and its offset copies.

    :param route: the centreline with lane stations, speed limits and stop points.
    :param offsets: [L] lateral offsets.
    :param polylines: [L, P, 2] offset polylines (point i of each is the shift of centreline point i).
    :param stations: [L, P] arc length of each offset polyline's points.
    """

    route: RoutePath
    offsets: np.ndarray
    polylines: np.ndarray
    stations: np.ndarray

    def to_path_station(self, centre_station: np.ndarray) -> np.ndarray:
        """:param centre_station: [...] stations on the centreline. :return: [L, ...] matching stations on each path."""
        s = np.asarray(centre_station, dtype=np.float64)
        return np.stack([np.interp(s, self.route.stations, st) for st in self.stations])


def build_proposal_paths(road_map: RoadMap, route_roadblock_ids: Sequence[str], pose: np.ndarray, config: ProposalConfig) -> ProposalPaths:
    """Centreline from the route lane ego is on, and the offset paths.

    :param road_map: the map.
    :param route_roadblock_ids: route.
    :param pose: [3] ego rear-axle pose.
    :param config: proposal config.
    :return: the paths; MapError when no route lane is near ego.
    """
    idm_cfg = IDMPlannerConfig(target_velocity=config.fallback_target_velocity, max_route_distance=config.max_route_distance)
    route = build_route_path(road_map, tuple(route_roadblock_ids), np.asarray(pose, dtype=np.float64), idm_cfg)
    offsets = np.asarray(config.lateral_offsets, dtype=np.float64)
    polys = np.stack([route.polyline if o == 0.0 else offset_polyline(route.polyline, float(o)) for o in offsets])
    stations = np.stack([arc_length(p) for p in polys])
    return ProposalPaths(route, offsets, polys, stations)


@dataclass(frozen=True)
class Proposals:
    """B = L x F unrolled proposals (path-major).

    :param poses: [B, T+1, 3] rear-axle poses on the paths (index 0 = ego's projection).
    :param stations: [B, T+1] stations along each proposal's own path.
    :param speeds: [B, T+1] IDM speeds.
    :param lateral_index: [B] path of each proposal.
    :param target_speed: [B] IDM target speed.
    :param lead_kind: [B] what the first step's leader was ("agent", "red_light", "route_end").
    """

    poses: np.ndarray
    stations: np.ndarray
    speeds: np.ndarray
    lateral_index: np.ndarray
    target_speed: np.ndarray
    lead_kind: Tuple[str, ...]

    def take(self, index: int, num_steps: Optional[int] = None) -> np.ndarray:
        """:param index: proposal. :param num_steps: steps after the present (default all). :return: [T'+1, 3] poses."""
        end = None if num_steps is None else num_steps + 1
        return self.poses[index, :end]


def red_light_stations(paths: ProposalPaths, traffic_lights: Dict[str, TrafficLightStatus], min_station: float) -> np.ndarray:
    """Centreline stations of red route connectors' stop points ahead of a station.

    :param paths: proposal paths.
    :param traffic_lights: connector id -> status.
    :param min_station: [m] stop points at or behind this are ignored (ego's front bumper is past them).
    :return: [R] stations.
    """
    out = [s for lid, s in paths.route.stop_stations.items() if traffic_lights.get(lid) == TrafficLightStatus.RED and s > min_station]
    return np.asarray(out, dtype=np.float64)


def generate_proposals(
    paths: ProposalPaths,
    ego_state: np.ndarray,
    observation: PDMObservation,
    red_lights: np.ndarray,
    num_steps: int,
    dt: float,
    config: ProposalConfig,
    vehicle: VehicleParameters = PACIFICA,
) -> Proposals:
    """Unroll every IDM policy along every path, batched.

    :param paths: proposal paths.
    :param ego_state: [EgoIndex.SIZE] present ego state.
    :param observation: forecast occupancy (steps past its horizon hold its last step).
    :param red_lights: [R] centreline stations of red stop points.
    :param num_steps: steps to unroll.
    :param dt: [s] step.
    :param config: proposal config.
    :param vehicle: ego geometry.
    :return: the proposals.
    """
    num_paths, num_fracs = len(paths.offsets), len(config.speed_limit_fractions)
    b = num_paths * num_fracs
    lat = np.repeat(np.arange(num_paths), num_fracs)  # [B] path-major
    route = paths.route
    s_centre, _, _ = project_points(route.polyline, ego_state[:2])
    s0 = paths.to_path_station(s_centre)  # [L]
    lane_idx = max(int(np.searchsorted(route.lane_start, float(s_centre), side="right")) - 1, 0)
    limit = float(route.lane_target_speed[lane_idx])
    target = np.tile(np.asarray(config.speed_limit_fractions, dtype=np.float64), num_paths) * limit  # [B]
    front = vehicle.front_length
    half_width = vehicle.half_width
    speed0 = max(float(ego_state[EgoIndex.VX]), 0.0)

    # objects on each path at the steps where leaders are searched (the first, then every n-th)
    update_steps = [t for t in range(1, num_steps + 1) if t == 1 or t % config.leading_agent_update_steps == 0]
    steps = np.minimum(np.asarray(update_steps, dtype=np.int64), observation.num_steps)
    m = observation.num_objects
    if m:
        poses = observation.poses[:, steps]  # [M, S, 3]
        # project onto the stretch ego can reach (projection cost grows with the polyline's length)
        reach = float(s_centre) + front + max(float(target.max()), float(speed0)) * num_steps * dt
        window, s_first = route.window(float(s_centre) - _WINDOW_BEHIND, reach + _WINDOW_AHEAD)
        sc, dc, hc = project_points(window, poses[..., :2])  # [M, S]
        sc = sc + s_first
        rel = poses[..., 2] - hc
        ext_s = 0.5 * observation.sizes[:, 0, None] * np.abs(np.cos(rel)) + 0.5 * observation.sizes[:, 1, None] * np.abs(np.sin(rel))
        ext_d = 0.5 * observation.sizes[:, 0, None] * np.abs(np.sin(rel)) + 0.5 * observation.sizes[:, 1, None] * np.abs(np.cos(rel))
        overlap = np.abs(dc[None] - paths.offsets[:, None, None]) <= ext_d[None] + half_width  # [L, M, S]
        overlap &= observation.active[:, steps][None]
        obj_centre = paths.to_path_station(sc)  # [L, M, S]
        obj_rear = paths.to_path_station(sc - ext_s)
        vel = observation.velocities[:, steps]  # [M, S, 2]
        obj_speed = vel[..., 0] * np.cos(hc) + vel[..., 1] * np.sin(hc)  # [M, S] along the path
        obj_speed = np.where(observation.is_static[:, None], 0.0, obj_speed)
    stops = paths.to_path_station(red_lights) if len(red_lights) else np.zeros((num_paths, 0))  # [L, R]
    ends = paths.stations[:, -1]  # [L]
    fixed = np.concatenate([stops[lat], ends[lat, None]], axis=1)  # [B, R+1] red stop points, path end
    if m:
        # per proposal: rear station of each object where it is in the corridor, else inf
        lat_rear = np.where(overlap[lat], obj_rear[lat], np.inf)  # [B, M, S]
        lat_centre = obj_centre[lat]  # [B, M, S]

    station = s0[lat].copy()  # [B]
    speed = np.full(b, speed0)
    stations, speeds = np.empty((b, num_steps + 1)), np.empty((b, num_steps + 1))
    stations[:, 0], speeds[:, 0] = station, speed
    lead_rear, lead_speed = ends[lat].copy(), np.zeros(b)
    kinds = ["route_end"] * b
    rows = np.arange(b)
    u = -1  # index into update_steps
    for t in range(1, num_steps + 1):
        if t == 1 or t % config.leading_agent_update_steps == 0:
            u += 1
            ahead = np.where(fixed > (station + front)[:, None], fixed, np.inf)
            j = np.argmin(ahead, axis=1)
            lead_rear, lead_speed = ahead[rows, j], np.zeros(b)
            if t == 1:
                kinds = ["red_light" if jj < stops.shape[1] else "route_end" for jj in j]
            if m:
                rear = np.where(lat_centre[:, :, u] > station[:, None], lat_rear[:, :, u], np.inf)  # [B, M]
                k = np.argmin(rear, axis=1)
                nearest = rear[rows, k]
                closer = nearest < lead_rear
                lead_rear = np.where(closer, nearest, lead_rear)
                lead_speed = np.where(closer, obj_speed[k, u], 0.0)
                if t == 1:
                    kinds = ["agent" if c else kd for c, kd in zip(closer, kinds)]
        acc = idm_acceleration(
            speed,
            np.maximum(lead_rear - (station + front), 0.0),
            lead_speed,
            target,
            config.min_gap_to_lead_agent,
            config.headway_time,
            config.accel_max,
            config.decel_max,
        )
        new_station, new_speed = idm_step(station, speed, acc, dt)
        # never let the bumper pass the leader's rear (forward Euler overshoots a stopped leader)
        limit_station = np.maximum(lead_rear - front, station)
        over = new_station > limit_station
        if over.any():
            new_speed = np.where(over, np.minimum(new_speed, (limit_station - station) / dt), new_speed)
            new_station = np.where(over, limit_station, new_station)
        station, speed = new_station, new_speed
        stations[:, t], speeds[:, t] = station, speed

    out = np.empty((b, num_steps + 1, 3))
    for li in range(num_paths):
        sel = lat == li
        out[sel] = interpolate_polyline(paths.polylines[li], stations[sel])
    out[..., 2] = wrap_angle(out[..., 2])
    return Proposals(out, stations, speeds, lat, target, tuple(kinds))
