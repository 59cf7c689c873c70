"""PDM-Closed's proposals: IDM speed profiles along the route centreline and laterally offset copies.

Behaviour follows tuplan_garage (``proposal/pdm_generator.py``, ``batch_idm_policy.py``,
``abstract_pdm_closed_planner.py``, ``utils/pdm_path.py`` and ``pdm_closed_planner.yaml``), rule by
rule, so that the same inputs give the same proposals (``benchmarks/tuplan_pdm_crosscheck.py``):

- the centreline is the route lane path from the lane ego is on (the IDM planner's
  :func:`~betop_planner.maps.route_path.build_route_path`, which searches the route graph), as the
  lanes' points one after another (a junction point appears twice) with each point's heading the
  direction to its lane's next point; poses along it are linear in x, y and the unwrapped heading;
- paths: the centreline's points shifted by each lateral offset (0, -1, +1 m: the centreline first) along their own
  heading's normal (the headings are kept);
- longitudinal policies: IDM (acceleration exponent 10) with target speed = fraction x speed limit
  of ego's lane (fractions 0.2 .. 1.0; 15 m/s where the lane has none), min gap 1 m, headway 1.5 s,
  accel 1.5 m/s^2, decel 3 m/s^2; 3 paths x 5 policies = 15 proposals; forward Euler (the speed
  is not clamped at 0);
- leaders, searched at every ``leading_agent_update_steps``-th step and held in between (at the
  first step the leader is the all-zero one tuplan_garage starts from: station 0, speed 0, so
  every proposal brakes at ``decel_max`` for one step unless ego stands): among the objects whose
  box intersects the path's corridor (the path from ego's station on as far as the fastest policy
  goes in the trajectory horizon, widened by ego's half width) and whose centre projects ahead of
  the proposal's station, the one nearest to ego's box; the gap is the distance between the
  boxes, the leader's speed its speed along ego's heading (0 for static objects). A red route
  lane connector is such an object (its polygon, speed 0). With none, the path's end is the
  leader, half a vehicle length behind.

Where it differs: objects are boxes of the forecast (tuplan_garage: polygons of its own
constant-velocity forecast, the same boxes for the constant-velocity motion model).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, Optional, Sequence, Tuple

import numpy as np
import shapely
from shapely.ops import substring

from betop_planner.common.geometry import arc_length, box_corners, polyline_headings, project_points, wrap_angle
from betop_planner.common.idm import idm_acceleration
from betop_planner.common.state import EgoIndex, TrafficLightStatus
from betop_planner.common.vehicle import PACIFICA, VehicleParameters, rear_axle_to_center
from betop_planner.maps.map_model import RoadMap
from betop_planner.maps.route_path import RoutePath, build_route_path
from betop_planner.planners.baselines import PlannerConfigError
from betop_planner.planners.idm_planner import IDMPlannerConfig
from betop_planner.planners.pdm.observation import PDMObservation

PDM_ACCELERATION_EXPONENT = 10.0  # tuplan_garage's BatchIDMPolicy (nuPlan's IDM agents use 4)
_MIN_PATH_STATION = 1e-5  # [m] tuplan_garage's PDMPath clips interpolation stations to [this, length]
RED_LIGHT_PREFIX = "red_light_"  # how a red connector is named among the leaders and the collided ids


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

    # the centreline first, as tuplan_garage orders its paths: equal scores go to the first proposal
    lateral_offsets: Tuple[float, ...] = (0.0, -1.0, 1.0)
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
    :param polylines: [L, P, 2] offset paths (point i of each is the shift of centreline point i;
        a junction point appears twice, once per lane).
    :param headings: [L, P] unwrapped heading of each point (the centreline's, for every path).
    :param stations: [L, P] arc length of each path's points.
    """

    route: RoutePath
    offsets: np.ndarray
    polylines: np.ndarray
    headings: np.ndarray
    stations: np.ndarray

    def poses_at(self, path: int, stations: np.ndarray) -> np.ndarray:
        """:param path: path index. :param stations: [...] stations along it.
        :return: [..., 3] poses, linear in x, y and the unwrapped heading (heading wrapped)."""
        st = self.stations[path]
        s = np.clip(np.asarray(stations, dtype=np.float64), _MIN_PATH_STATION, st[-1])
        out = np.empty(s.shape + (3,))
        out[..., 0] = np.interp(s, st, self.polylines[path, :, 0])
        out[..., 1] = np.interp(s, st, self.polylines[path, :, 1])
        out[..., 2] = wrap_angle(np.interp(s, st, self.headings[path]))
        return out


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
    lanes = [road_map.lane(i).centerline for i in route.lane_ids]
    points = np.concatenate(lanes)  # [P, 2]
    # each lane's own point headings (as the map's discrete baseline paths give them), unwrapped over the path
    headings = np.unwrap(np.concatenate([polyline_headings(c) for c in lanes]))
    offsets = np.asarray(config.lateral_offsets, dtype=np.float64)
    normal = np.stack([-np.sin(headings), np.cos(headings)], -1)  # [P, 2]
    polys = points[None] + offsets[:, None, None] * normal[None]  # [L, P, 2]
    stations = np.stack([arc_length(p) for p in polys])
    return ProposalPaths(route, offsets, polys, np.broadcast_to(headings, stations.shape).copy(), stations)


@dataclass(frozen=True)
class Proposals:
    """B = L x F unrolled proposals (path-major).

    :param poses: [B, T+1, 3] rear-axle poses on the paths (index 0 = ego's projection).
    :param stations: [B, T+1] stations along each proposal's own path.
    :param speeds: [B, T+1] IDM speeds.
    :param lateral_index: [B] path of each proposal.
    :param target_speed: [B] IDM target speed.
    :param lead_kind: [B] what the first searched leader was ("agent", "red_light", "route_end").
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


@dataclass(frozen=True)
class RedLights:
    """Red route lane connectors, obstacles of the leader search (tuplan_garage's red-light polygons).

    :param ids: [R] names (``red_light_<connector id>``).
    :param polygons: [R] the connectors' polygons.
    """

    ids: Tuple[str, ...]
    polygons: np.ndarray

    @staticmethod
    def of_route(
        road_map: RoadMap, route_lane_ids: Sequence[str], traffic_lights: Dict[str, TrafficLightStatus], ignored: Sequence[str] = ()
    ) -> "RedLights":
        """:param road_map: the map. :param route_lane_ids: lanes of the route's roadblocks.
        :param traffic_lights: connector id -> status. :param ignored: names to leave out (ego was inside them).
        :return: the red connectors of the route."""
        skip = set(ignored)
        ids = [lid for lid in route_lane_ids if traffic_lights.get(lid) == TrafficLightStatus.RED and RED_LIGHT_PREFIX + lid not in skip]
        polys = np.empty(len(ids), dtype=object)
        polys[:] = [road_map.lane(lid).polygon for lid in ids]
        return RedLights(tuple(RED_LIGHT_PREFIX + lid for lid in ids), polys)

    def containing(self, ego_state: np.ndarray, vehicle: VehicleParameters = PACIFICA) -> Tuple[str, ...]:
        """:param ego_state: [>= 3] ego rear-axle pose. :param vehicle: ego geometry.
        :return: the names of the connectors ego's footprint lies within (ignored from then on)."""
        if not self.ids:
            return ()
        center = rear_axle_to_center(np.asarray(ego_state[: EgoIndex.HEADING + 1], dtype=np.float64), vehicle)
        ego = shapely.polygons(box_corners(center, vehicle.length, vehicle.width))
        return tuple(i for i, inside in zip(self.ids, shapely.within(ego, self.polygons)) if inside)

    @staticmethod
    def none() -> "RedLights":
        """:return: no red lights."""
        return RedLights((), np.empty(0, dtype=object))


def red_light_stations(paths: ProposalPaths, traffic_lights: Dict[str, TrafficLightStatus], min_station: float) -> np.ndarray:
    """Centreline stations of red route connectors' stop points ahead of a station.

    :param paths: proposal paths.
    :param traffic_lights: connector id -> status.
    :param min_station: [m] stop points at or behind this are ignored (ego's front bumper is past them).
    :return: [R] stations.
    """
    out = [s for lid, s in paths.route.stop_stations.items() if traffic_lights.get(lid) == TrafficLightStatus.RED and s > min_station]
    return np.asarray(out, dtype=np.float64)


def _corridor(paths: ProposalPaths, path: int, start: float, length: float, half_width: float) -> object:
    """The path's points from ``start`` for ``length`` metres, widened by ``half_width`` (square caps)."""
    st = paths.stations[path]
    end = float(np.clip(start + length, 0.0, st[-1]))
    start = float(np.clip(start, 0.0, st[-1]))
    inside = (st >= start) & (st <= end)
    if inside.sum() > 1:
        line = shapely.linestrings(paths.polylines[path][inside])
    else:  # fewer than two points in the stretch: cut the line itself
        line = substring(shapely.linestrings(paths.polylines[path]), start, end)
    return shapely.buffer(line, half_width, cap_style="square")


def generate_proposals(
    paths: ProposalPaths,
    ego_state: np.ndarray,
    observation: PDMObservation,
    red_lights: RedLights,
    num_steps: int,
    dt: float,
    config: ProposalConfig,
    vehicle: VehicleParameters = PACIFICA,
    batch_steps: Optional[int] = None,
) -> Proposals:
    """Unroll every IDM policy along every path (tuplan_garage's ``PDMGenerator``, all steps at once).

    :param paths: proposal paths.
    :param ego_state: [EgoIndex.SIZE] present ego state.
    :param observation: forecast occupancy (steps past its horizon hold its last step).
    :param red_lights: red route connectors.
    :param num_steps: steps to unroll.
    :param dt: [s] step.
    :param config: proposal config.
    :param vehicle: ego geometry.
    :param batch_steps: the steps tuplan_garage unrolls for all proposals together (its proposal
        horizon; the rest it unrolls for the chosen one alone); default all.
    :return: the proposals.
    """
    batch_steps = num_steps if batch_steps is None else batch_steps
    num_paths, num_fracs = len(paths.offsets), len(config.speed_limit_fractions)
    b = num_paths * num_fracs
    lat = np.repeat(np.arange(num_paths), num_fracs)  # [B] path-major
    route = paths.route
    s_centre, _, _ = project_points(route.polyline, ego_state[:2])
    lane_idx = max(int(np.searchsorted(route.lane_start, float(s_centre), side="right")) - 1, 0)
    limit = float(route.lane_target_speed[lane_idx])
    target = np.tile(np.asarray(config.speed_limit_fractions, dtype=np.float64), num_paths) * limit  # [B]
    s0 = np.array([float(project_points(paths.polylines[li], ego_state[:2])[0]) for li in range(num_paths)])  # [L]
    corridors = [_corridor(paths, li, s0[li], float(target.max()) * num_steps * dt, vehicle.half_width) for li in range(num_paths)]
    path_end = paths.stations[:, -1]  # [L]

    search_steps = [t for t in range(1, num_steps + 1) if t % config.leading_agent_update_steps == 0]
    candidates = _LeaderCandidates.build(paths, observation, red_lights, corridors, np.minimum(search_steps, observation.num_steps))

    station = s0[lat].copy()  # [B]
    speed = np.full(b, float(ego_state[EgoIndex.VX]))
    stations, speeds = np.empty((b, num_steps + 1)), np.empty((b, num_steps + 1))
    stations[:, 0], speeds[:, 0] = station, speed
    # tuplan_garage's leader before the first search: all zeros (station 0, speed 0, no rear length)
    lead_station, lead_speed, lead_rear = np.zeros(b), np.zeros(b), np.zeros(b)
    kinds = ["route_end"] * b
    u = 0  # index into search_steps
    for t in range(1, num_steps + 1):
        if u < len(search_steps) and t == search_steps[u]:
            pose = _poses(paths, lat, station)  # the proposals' poses at the previous step
            near_station, near_speed, found = candidates.nearest(u, lat, station, pose, vehicle)
            lead_station, lead_speed, lead_rear = _fill_leaders(lat, near_station, near_speed, found, path_end, vehicle, t <= batch_steps)
            if u == 0:
                kinds = ["route_end" if f == "" else ("red_light" if f.startswith(RED_LIGHT_PREFIX) else "agent") for f in found]
            u += 1
        acc = idm_acceleration(
            speed,
            lead_station - station - lead_rear,
            lead_speed,
            target,
            config.min_gap_to_lead_agent,
            config.headway_time,
            config.accel_max,
            config.decel_max,
            exponent=PDM_ACCELERATION_EXPONENT,
        )
        station, speed = station + dt * speed, speed + dt * acc
        stations[:, t], speeds[:, t] = station, speed
    poses = _poses(paths, lat, stations)
    return Proposals(poses, stations, speeds, lat, target, tuple(kinds))


def _poses(paths: ProposalPaths, lat: np.ndarray, stations: np.ndarray) -> np.ndarray:
    """:param paths: proposal paths. :param lat: [B] path of each proposal. :param stations: [B, ...] stations.
    :return: [B, ..., 3] the poses at those stations on each proposal's path."""
    out = np.empty(np.shape(stations) + (3,))
    for li in np.unique(lat):
        sel = lat == li
        out[sel] = paths.poses_at(int(li), stations[sel])
    return out


@dataclass(frozen=True)
class _LeaderCandidates:
    """What the leader search needs of the objects at every search step, computed at once.

    :param polygons: [S, K] object polygons (the forecast boxes, then the red connectors).
    :param names: [K] their names. :param speed: [S, K] their speeds (0 for static objects and red lights).
    :param heading: [S, K] their headings. :param valid: [S, K] they take part (exist, not ignored).
    :param in_corridor: [S, L, K] they intersect the path's corridor.
    :param progress: [S, L, K] their centroids' stations on each path.
    """

    polygons: np.ndarray
    names: np.ndarray
    speed: np.ndarray
    heading: np.ndarray
    valid: np.ndarray
    in_corridor: np.ndarray
    progress: np.ndarray

    @staticmethod
    def build(
        paths: ProposalPaths, observation: PDMObservation, red_lights: RedLights, corridors: Sequence[object], steps: np.ndarray
    ) -> "_LeaderCandidates":
        """:param paths: proposal paths. :param observation: occupancy. :param red_lights: red connectors.
        :param corridors: [L] path corridors. :param steps: [S] observation step of each search.
        :return: the candidates."""
        num_steps, num_red = len(steps), len(red_lights.ids)
        poses = observation.poses[:, steps].transpose(1, 0, 2)  # [S, M, 3]
        if observation.num_objects:
            corners = box_corners(poses, observation.sizes[None, :, 0], observation.sizes[None, :, 1])  # [S, M, 4, 2]
            boxes = shapely.polygons(corners)
        else:
            boxes = np.empty((num_steps, 0), dtype=object)
        polygons = np.concatenate([boxes, np.broadcast_to(red_lights.polygons, (num_steps, num_red))], axis=1)  # [S, K]
        names = np.concatenate([np.asarray(observation.ids, dtype=object), np.asarray(red_lights.ids, dtype=object)])
        obj_speed = np.where(observation.is_static[None], 0.0, observation.speeds[:, steps].T)  # [S, M]
        speed = np.concatenate([obj_speed, np.zeros((num_steps, num_red))], axis=1)  # red lights stand
        heading = np.concatenate([poses[..., 2], np.zeros((num_steps, num_red))], axis=1)
        valid = np.concatenate([observation.active[:, steps].T, np.ones((num_steps, num_red), dtype=bool)], axis=1)
        if polygons.size:
            # a box's centroid is its centre; a red connector's is its polygon's
            centroid = np.concatenate(
                [poses[..., :2], np.broadcast_to(shapely.get_coordinates(shapely.centroid(red_lights.polygons)), (num_steps, num_red, 2))], axis=1
            )
            in_corridor = np.stack([shapely.intersects(polygons, c) for c in corridors], axis=1) & valid[:, None]  # [S, L, K]
            # only the objects in a corridor are ever asked for (the projection onto a whole path is costly)
            progress = np.full(in_corridor.shape, np.nan)
            for li in range(len(corridors)):
                where = np.nonzero(in_corridor[:, li])
                if len(where[0]):
                    progress[where[0], li, where[1]] = project_points(paths.polylines[li], centroid[where])[0]
        else:
            in_corridor = np.zeros((num_steps, len(corridors), 0), dtype=bool)
            progress = np.zeros((num_steps, len(corridors), 0))
        return _LeaderCandidates(polygons, names, speed, heading, valid, in_corridor, progress)

    def nearest(
        self, search: int, lat: np.ndarray, station: np.ndarray, pose: np.ndarray, vehicle: VehicleParameters
    ) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Each proposal's nearest object ahead at one search.

        Among the objects in the path's corridor whose centroid projects ahead of the proposal's
        station, the one nearest to ego's box at the proposal's pose.

        :param search: index of the search. :param lat: [B] path of each proposal.
        :param station: [B] proposal stations (previous step). :param pose: [B, 3] their rear-axle poses.
        :param vehicle: ego geometry.
        :return: ([B] its station (ego's station + the boxes' distance), [B] its speed along ego's
            heading, [B] its name, "" where none).
        """
        b = len(lat)
        lead_station, lead_speed, found = np.zeros(b), np.zeros(b), np.full(b, "", dtype=object)
        if not self.in_corridor[search].any():  # nothing in any corridor: the free road for all
            return lead_station, lead_speed, found
        ego_polys = shapely.polygons(box_corners(rear_axle_to_center(pose, vehicle), vehicle.length, vehicle.width))  # [B]
        for li in np.unique(lat):
            rows = np.nonzero(lat == li)[0]
            cand = np.nonzero(self.in_corridor[search, li])[0]
            if not len(cand):
                continue
            ahead = self.progress[search, li, cand][None] > station[rows, None]  # [R, C]
            dist = np.full(ahead.shape, np.inf)
            if ahead.any():
                r, c = np.nonzero(ahead)
                dist[r, c] = shapely.distance(ego_polys[rows[r]], self.polygons[search, cand[c]])
            best = np.argmin(dist, axis=1)
            near = dist[np.arange(len(rows)), best]
            has = np.isfinite(near)
            k = cand[best]
            lead_station[rows] = np.where(has, station[rows] + near, 0.0)
            lead_speed[rows] = np.where(has, self.speed[search, k] * np.cos(self.heading[search, k] - pose[rows, 2]), 0.0)
            found[rows] = np.where(has, self.names[k], "")
        return lead_station, lead_speed, found


def _fill_leaders(
    lat: np.ndarray,
    near_station: np.ndarray,
    near_speed: np.ndarray,
    found: np.ndarray,
    path_end: np.ndarray,
    vehicle: VehicleParameters,
    shared: bool,
) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The IDM leader state of each proposal, as tuplan_garage's generator writes it.

    tuplan_garage fills one (station, speed, rear length) record per path and search, proposal
    after proposal, and sets only some of its fields: an object sets the station and (unless a
    red light) the speed, the free road the path's end and half a vehicle length. Fields it does
    not set keep the previous proposal's values. Over the proposal horizon all proposals of a path
    share the record (``shared``); the chosen one's extension starts each search from zeros.

    :param lat: [B] path of each proposal. :param near_station: [B] station of the nearest object ahead.
    :param near_speed: [B] its speed along ego. :param found: [B] its name ("" where none).
    :param path_end: [L] path lengths. :param vehicle: ego geometry. :param shared: the record is shared.
    :return: ([B] leader station, [B] leader speed, [B] leader rear length).
    """
    out = np.zeros((len(lat), 3))
    record = np.zeros(3)
    previous = -1
    for i, li in enumerate(lat):
        if not shared or li != previous:
            record = np.zeros(3)
            previous = int(li)
        name = str(found[i])
        if name:
            record[0] = near_station[i]
            if not name.startswith(RED_LIGHT_PREFIX):
                record[1] = near_speed[i]
        else:
            record[0], record[2] = path_end[li], 0.5 * vehicle.length
        out[i] = record
    return out[:, 0], out[:, 1], out[:, 2]
