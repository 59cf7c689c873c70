"""Route search on the map model: the lane path ego follows along its route, with lane start
stations, target speeds and stop stations. IDM, PDM-Closed's proposals, BeTop's PDM scoring mode
and PDMScore's centreline all use this one search.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, List, Protocol, Tuple

import numpy as np

from betop_planner.common.geometry import arc_length, project_points
from betop_planner.maps.map_model import MapError, RoadMap

_JUNCTION_TOLERANCE = 1e-3  # [m] lane_path_centerline's rule for dropping a duplicated junction point


class RouteSearchSettings(Protocol):
    """What the search reads from a planner's config (``IDMPlannerConfig`` has these fields)."""

    # read-only properties, so frozen dataclasses such as IDMPlannerConfig match
    @property
    def max_route_distance(self) -> float: ...
    @property
    def use_speed_limit(self) -> bool: ...
    @property
    def target_velocity(self) -> float: ...


@dataclass(frozen=True)
class RoutePath:
    """The centreline ego follows and where its lanes start, for station lookups.

    :param lane_ids: lanes and connectors in driving order.
    :param polyline: [P, 2] concatenated centrelines.
    :param stations: [P] arc length of each polyline point.
    :param lane_start: [L] station where each lane starts.
    :param lane_target_speed: [L] desired speed on each lane [m/s].
    :param stop_stations: connector id -> station of its stop point (stop line, else its start).
    """

    lane_ids: Tuple[str, ...]
    polyline: np.ndarray
    stations: np.ndarray
    lane_start: np.ndarray
    lane_target_speed: np.ndarray
    stop_stations: Dict[str, float]

    @property
    def length(self) -> float:
        """:return: [m] path length."""
        return float(self.stations[-1])

    def window(self, start: float, stop: float) -> Tuple[np.ndarray, float]:
        """:param start: [m] first station. :param stop: [m] last station.
        :return: the polyline points covering [start, stop] (at least one segment) and the station of the first."""
        st = self.stations
        i0 = max(int(np.searchsorted(st, start, side="right")) - 1, 0)
        i1 = min(int(np.searchsorted(st, stop, side="left")) + 1, len(st))
        if i1 - i0 < 2:
            i1 = min(i0 + 2, len(st))
            i0 = max(i1 - 2, 0)
        return self.polyline[i0:i1], float(st[i0])


def build_route_path(road_map: RoadMap, route_roadblock_ids: Tuple[str, ...], pose: np.ndarray, config: RouteSearchSettings) -> RoutePath:
    """The route lane path from the route lane best matching a pose.

    :param road_map: the map.
    :param route_roadblock_ids: route, in driving order.
    :param pose: [3] ego rear-axle pose.
    :param config: search settings (target speed fallback, search distance), e.g. an IDM planner config.
    :return: the path; MapError when no route lane lies within ``config.max_route_distance``.
    """
    route_lanes = [lid for rb in route_roadblock_ids for lid in road_map.roadblock(rb).lane_ids]
    lane = road_map.nearest_lane(pose, candidates=route_lanes, max_distance=config.max_route_distance)
    if lane is None:
        raise MapError(f"no route lane within {config.max_route_distance} m of ego pose {tuple(np.round(pose, 2))} on map '{road_map.name}'")
    lane_ids = tuple(road_map.route_lane_path(route_roadblock_ids, lane.id))
    polyline = road_map.lane_path_centerline(lane_ids)
    lanes = [road_map.lane(i) for i in lane_ids]
    starts = [0.0]
    for prev, nxt in zip(lanes[:-1], lanes[1:]):
        gap = float(np.linalg.norm(nxt.centerline[0] - prev.centerline[-1]))
        starts.append(starts[-1] + prev.length + (gap if gap >= _JUNCTION_TOLERANCE else 0.0))
    limits = np.array([ln.speed_limit if (config.use_speed_limit and ln.speed_limit is not None) else config.target_velocity for ln in lanes])
    stop_lines: Dict[str, List[np.ndarray]] = {}
    for line in road_map.stop_lines.values():
        stop_lines.setdefault(line.lane_id, []).append(line.polygon)
    stop_stations: Dict[str, float] = {}
    for i, ln in enumerate(lanes):
        if not ln.is_connector:
            continue
        stop = starts[i]
        if ln.id in stop_lines:
            pts = np.concatenate(stop_lines[ln.id])  # [Q, 2]
            stop = float(project_points(polyline, pts)[0].min())
        stop_stations[ln.id] = stop
    return RoutePath(lane_ids, polyline, arc_length(polyline), np.asarray(starts), limits, stop_stations)
