"""The map every part of the package reads: an immutable set of lanes, lane connectors,
roadblocks, crosswalks and stop lines, indexed once with shapely STRtrees.

It follows nuPlan's vocabulary: a *lane* belongs to a *roadblock* (nuPlan's lane group); a
*lane connector* (``Lane.is_connector``) belongs to a *roadblock connector*; a route is a
sequence of roadblock / roadblock-connector ids.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass, field
from typing import Dict, Iterable, List, Optional, Sequence, Tuple

import numpy as np
import shapely
from shapely.geometry import Polygon
from shapely.strtree import STRtree

from betop_planner.common.geometry import arc_length, project_points, wrap_angle

#: [m] buffer of a map's drivable union: closes slivers between lane polygons built from sampled boundaries
DRIVABLE_AREA_BUFFER = 0.05


class MapError(ValueError):
    """A map object is malformed or a query names an object the map does not hold."""


def _as_polyline(name: str, obj_id: str, value: np.ndarray) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 2 or arr.shape[0] < 2:
        raise MapError(f"{name} of map object '{obj_id}' must be a [P>=2, 2] polyline, got shape {arr.shape}")
    if not np.isfinite(arr).all():
        raise MapError(f"{name} of map object '{obj_id}' holds non-finite coordinates")
    return arr


@dataclass(frozen=True)
class Lane:
    """A lane or lane connector.

    :param id: unique id.
    :param roadblock_id: id of the roadblock (or roadblock connector) it belongs to.
    :param centerline: [P, 2] baseline path in driving direction.
    :param left_boundary: [P', 2] left boundary in driving direction.
    :param right_boundary: [P'', 2] right boundary in driving direction.
    :param speed_limit: [m/s] speed limit, ``None`` when unknown.
    :param predecessors: ids of lanes/connectors feeding into this one.
    :param successors: ids of lanes/connectors this one leads to.
    :param is_connector: True for a lane connector (inside an intersection or a merge).
    :param left_neighbor: id of the adjacent lane to the left in the same roadblock, if any.
    :param right_neighbor: id of the adjacent lane to the right, if any.
    :param has_traffic_light: True when a traffic light governs entry into this connector.
    """

    id: str
    roadblock_id: str
    centerline: np.ndarray
    left_boundary: np.ndarray
    right_boundary: np.ndarray
    speed_limit: Optional[float] = None
    predecessors: Tuple[str, ...] = ()
    successors: Tuple[str, ...] = ()
    is_connector: bool = False
    left_neighbor: Optional[str] = None
    right_neighbor: Optional[str] = None
    has_traffic_light: bool = False
    polygon: Polygon = field(init=False, repr=False, compare=False)
    length: float = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.centerline is None:
            raise MapError(f"lane '{self.id}' has no centerline")
        object.__setattr__(self, "centerline", _as_polyline("centerline", self.id, self.centerline))
        object.__setattr__(self, "left_boundary", _as_polyline("left_boundary", self.id, self.left_boundary))
        object.__setattr__(self, "right_boundary", _as_polyline("right_boundary", self.id, self.right_boundary))
        object.__setattr__(self, "predecessors", tuple(self.predecessors))
        object.__setattr__(self, "successors", tuple(self.successors))
        if self.speed_limit is not None and not (np.isfinite(self.speed_limit) and self.speed_limit > 0):
            raise MapError(f"lane '{self.id}' has an invalid speed limit {self.speed_limit}")
        ring = np.concatenate([self.left_boundary, self.right_boundary[::-1]])
        poly = shapely.make_valid(Polygon(ring))
        if poly.geom_type != "Polygon":  # make_valid may split a self-touching ring; keep the area
            poly = shapely.convex_hull(poly) if poly.area == 0 else max(getattr(poly, "geoms", [poly]), key=lambda g: g.area)
        object.__setattr__(self, "polygon", poly)
        object.__setattr__(self, "length", float(arc_length(self.centerline)[-1]))

    @property
    def width(self) -> float:
        """:return: [m] mean width, from the polygon area over the centreline length."""
        return float(self.polygon.area / max(self.length, 1e-6))


@dataclass(frozen=True)
class Roadblock:
    """A group of parallel lanes (or of connectors: ``is_connector``).

    :param id: unique id.
    :param lane_ids: ids of its lanes, ordered left to right where that is meaningful.
    :param is_connector: True for a roadblock connector.
    :param predecessors: roadblock ids before it.
    :param successors: roadblock ids after it.
    :param polygon: outline; the union of its lanes' polygons when ``None``.
    """

    id: str
    lane_ids: Tuple[str, ...]
    is_connector: bool = False
    predecessors: Tuple[str, ...] = ()
    successors: Tuple[str, ...] = ()
    polygon: Optional[Polygon] = None


@dataclass(frozen=True)
class Crosswalk:
    """A pedestrian crossing. :param id: unique id. :param polygon: [P, 2] outline."""

    id: str
    polygon: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "polygon", _as_polyline("polygon", self.id, self.polygon))


@dataclass(frozen=True)
class StopLine:
    """A stop line in front of a connector.

    :param id: unique id.
    :param polygon: [P, 2] outline.
    :param lane_id: the lane connector it guards.
    :param kind: 'traffic_light', 'stop_sign' or 'yield'.
    """

    id: str
    polygon: np.ndarray
    lane_id: str
    kind: str = "traffic_light"

    def __post_init__(self) -> None:
        object.__setattr__(self, "polygon", _as_polyline("polygon", self.id, self.polygon))
        if self.kind not in ("traffic_light", "stop_sign", "yield"):
            raise MapError(f"stop line '{self.id}' has unknown kind '{self.kind}'")


class RoadMap:
    """Immutable map with spatial indices and route search.

    :param name: map name (used in logs and in nuPlan's map adapter).
    :param lanes: lanes and lane connectors.
    :param roadblocks: roadblocks and roadblock connectors.
    :param crosswalks: pedestrian crossings.
    :param stop_lines: stop lines.
    :param extra_drivable_areas: polygons drivable beyond the lanes (car parks, shoulders).
    :param drivable_buffer: [m] buffer of the drivable union (0: the union as it is, for a map whose
        ``extra_drivable_areas`` already are a finished drivable surface, such as nuPlan's layer).
    """

    def __init__(
        self,
        name: str,
        lanes: Iterable[Lane],
        roadblocks: Iterable[Roadblock],
        crosswalks: Iterable[Crosswalk] = (),
        stop_lines: Iterable[StopLine] = (),
        extra_drivable_areas: Iterable[np.ndarray] = (),
        drivable_buffer: float = DRIVABLE_AREA_BUFFER,
    ) -> None:
        self.name = name
        self.lanes: Dict[str, Lane] = {}
        for lane in lanes:
            if lane.id in self.lanes:
                raise MapError(f"duplicate lane id '{lane.id}'")
            self.lanes[lane.id] = lane
        self.roadblocks: Dict[str, Roadblock] = {}
        for rb in roadblocks:
            if rb.id in self.roadblocks:
                raise MapError(f"duplicate roadblock id '{rb.id}'")
            missing = [lid for lid in rb.lane_ids if lid not in self.lanes]
            if missing:
                raise MapError(f"roadblock '{rb.id}' names unknown lanes {missing}")
            if rb.polygon is None:
                poly = shapely.union_all([self.lanes[lid].polygon for lid in rb.lane_ids])
                rb = Roadblock(rb.id, tuple(rb.lane_ids), rb.is_connector, tuple(rb.predecessors), tuple(rb.successors), poly)
            self.roadblocks[rb.id] = rb
        for lane in self.lanes.values():
            if lane.roadblock_id not in self.roadblocks:
                raise MapError(f"lane '{lane.id}' names unknown roadblock '{lane.roadblock_id}'")
            for other in lane.successors + lane.predecessors:
                if other not in self.lanes:
                    raise MapError(f"lane '{lane.id}' links to unknown lane '{other}'")
        self.crosswalks: Dict[str, Crosswalk] = {c.id: c for c in crosswalks}
        self.stop_lines: Dict[str, StopLine] = {s.id: s for s in stop_lines}
        for s in self.stop_lines.values():
            if s.lane_id not in self.lanes:
                raise MapError(f"stop line '{s.id}' guards unknown lane '{s.lane_id}'")
        self.extra_drivable_areas = [Polygon(np.asarray(p, dtype=np.float64)) for p in extra_drivable_areas]

        self._lane_ids: List[str] = list(self.lanes)
        self._lane_tree = STRtree([self.lanes[i].polygon for i in self._lane_ids])
        self._centerline_tree = STRtree([shapely.LineString(self.lanes[i].centerline) for i in self._lane_ids])
        self._crosswalk_ids: List[str] = list(self.crosswalks)
        self._crosswalk_tree = STRtree([Polygon(self.crosswalks[i].polygon) for i in self._crosswalk_ids])
        self._rb_ids: List[str] = list(self.roadblocks)
        self._rb_tree = STRtree([self.roadblocks[i].polygon for i in self._rb_ids])
        drivable = shapely.union_all([rb.polygon for rb in self.roadblocks.values()] + self.extra_drivable_areas)
        # a tiny buffer closes slivers between adjacent lane polygons built from sampled boundaries;
        # a map rebuilt from a surface that was buffered already passes 0 so the road does not grow twice
        self.drivable_area = drivable.buffer(drivable_buffer) if drivable_buffer > 0 else drivable
        shapely.prepare(self.drivable_area)

    # ------------------------------------------------------------------ lookups
    def lane(self, lane_id: str) -> Lane:
        """:param lane_id: lane or connector id. :return: the lane; MapError if unknown."""
        try:
            return self.lanes[lane_id]
        except KeyError:
            raise MapError(f"map '{self.name}' has no lane '{lane_id}'") from None

    def roadblock(self, roadblock_id: str) -> Roadblock:
        """:param roadblock_id: roadblock id. :return: the roadblock; MapError if unknown."""
        try:
            return self.roadblocks[roadblock_id]
        except KeyError:
            raise MapError(f"map '{self.name}' has no roadblock '{roadblock_id}'") from None

    # ------------------------------------------------------------------ spatial queries
    def lanes_in_radius(self, point: Sequence[float] | np.ndarray, radius: float, include_connectors: bool = True) -> List[Lane]:
        """Lanes whose polygon lies within ``radius`` of a point, in map order (deterministic).

        :param point: (x, y).
        :param radius: [m] search radius.
        :param include_connectors: also return lane connectors.
        :return: lanes.
        """
        idx = self._lane_tree.query(shapely.Point(point[0], point[1]), predicate="dwithin", distance=radius)
        lanes = [self.lanes[self._lane_ids[i]] for i in np.sort(idx)]
        return [ln for ln in lanes if include_connectors or not ln.is_connector]

    def crosswalks_in_radius(self, point: Sequence[float] | np.ndarray, radius: float) -> List[Crosswalk]:
        """:param point: (x, y). :param radius: [m]. :return: crosswalks within radius, in map order."""
        if not self._crosswalk_ids:
            return []
        idx = self._crosswalk_tree.query(shapely.Point(point[0], point[1]), predicate="dwithin", distance=radius)
        return [self.crosswalks[self._crosswalk_ids[i]] for i in np.sort(idx)]

    def lanes_containing(self, point: Sequence[float] | np.ndarray) -> List[Lane]:
        """:param point: (x, y). :return: every lane/connector whose polygon contains the point."""
        idx = self._lane_tree.query(shapely.Point(point[0], point[1]), predicate="intersects")
        return [self.lanes[self._lane_ids[i]] for i in np.sort(idx)]

    def roadblocks_containing(self, point: Sequence[float] | np.ndarray) -> List[Roadblock]:
        """:param point: (x, y). :return: roadblocks whose polygon contains the point."""
        idx = self._rb_tree.query(shapely.Point(point[0], point[1]), predicate="intersects")
        return [self.roadblocks[self._rb_ids[i]] for i in np.sort(idx)]

    def nearest_lane(
        self,
        pose: Sequence[float] | np.ndarray,
        heading_weight: float = 2.0,
        candidates: Optional[Iterable[str]] = None,
        max_distance: float = 50.0,
    ) -> Optional[Lane]:
        """The lane that best matches a pose: smallest lateral distance plus a heading penalty.

        :param pose: (x, y) or (x, y, heading); heading is used when given.
        :param heading_weight: [m/rad] cost of heading misalignment.
        :param candidates: restrict to these lane ids.
        :param max_distance: [m] ignore lanes farther than this.
        :return: the best lane, or None when none is within max_distance.
        """
        lanes = [self.lane(i) for i in candidates] if candidates is not None else self.lanes_in_radius(pose[:2], max_distance)
        best, best_cost = None, np.inf
        for lane in lanes:
            station, lateral, seg_heading = project_points(lane.centerline, np.asarray(pose[:2], dtype=np.float64))
            cost = abs(float(lateral))
            # beyond the ends the projection clamps: count the overshoot as distance
            if len(pose) > 2:
                cost += heading_weight * abs(float(wrap_angle(pose[2] - seg_heading)))
            if cost < best_cost and abs(float(lateral)) <= max_distance:
                best, best_cost = lane, cost
        return best

    def is_in_drivable_area(self, points: np.ndarray) -> np.ndarray:
        """Vectorised drivable-area test.

        :param points: [..., 2] points.
        :return: [...] bool, True where the point is on the drivable area.
        """
        pts = np.asarray(points, dtype=np.float64)
        return shapely.contains_xy(self.drivable_area, pts[..., 0], pts[..., 1])

    def lane_in_drivable_interior(self, lane_id: str) -> bool:
        """Whether a lane's polygon lies in the drivable area's interior, touching none of its
        boundary (GEOS ``contains_properly``): every point inside the lane is then on the drivable
        area, and area tests that know the lane already can skip the drivable one. Computed once
        per lane, on first use.

        :param lane_id: lane or connector id.
        :return: the answer.
        """
        # filled on demand; set here, not in __init__, so that maps pickled by older versions work too
        answers: Dict[str, bool] = self.__dict__.setdefault("_lane_in_drivable_interior", {})
        known = answers.get(lane_id)
        if known is None:
            known = answers[lane_id] = bool(shapely.contains_properly(self.drivable_area, self.lane(lane_id).polygon))
        return known

    def polygons_in_drivable_area(self, polygons: Sequence[Polygon]) -> np.ndarray:
        """:param polygons: shapely polygons (e.g. ego footprints). :return: [N] bool, fully inside."""
        return shapely.within(np.asarray(polygons, dtype=object), self.drivable_area)

    # ------------------------------------------------------------------ routing
    def validate_route(self, route_roadblock_ids: Sequence[str], context: str = "") -> Tuple[str, ...]:
        """Check that a route is usable: non-empty, known roadblocks, at least one lane.

        :param route_roadblock_ids: the route.
        :param context: who asks, for the message (e.g. "IDM planner, scenario 'cut_in/0001'").
        :return: the route as a tuple; MapError naming the problem otherwise.
        """
        route = tuple(route_roadblock_ids)
        where = f" ({context})" if context else ""
        if not route:
            raise MapError(f"empty route{where}")
        lanes = [lid for rb in route for lid in self.roadblock(rb).lane_ids]  # names an unknown id
        if not lanes:
            raise MapError(f"route {list(route)} holds no lanes on map '{self.name}'{where}")
        return route

    def route_roadblocks(self, start_roadblock: str, goal_roadblock: str) -> List[str]:
        """Shortest roadblock sequence (Dijkstra over roadblock successors, cost = mean lane length).

        :param start_roadblock: roadblock id to start from.
        :param goal_roadblock: roadblock id to reach.
        :return: roadblock ids from start to goal inclusive; MapError if unreachable.
        """
        self.roadblock(start_roadblock)
        self.roadblock(goal_roadblock)
        dist = {start_roadblock: 0.0}
        prev: Dict[str, str] = {}
        heap = [(0.0, start_roadblock)]
        while heap:
            d, rb_id = heapq.heappop(heap)
            if rb_id == goal_roadblock:
                break
            if d > dist[rb_id]:
                continue
            for nxt in self.roadblocks[rb_id].successors:
                rb = self.roadblock(nxt)
                cost = d + float(np.mean([self.lanes[i].length for i in rb.lane_ids])) if rb.lane_ids else d
                if cost < dist.get(nxt, np.inf):
                    dist[nxt], prev[nxt] = cost, rb_id
                    heapq.heappush(heap, (cost, nxt))
        if goal_roadblock not in dist:
            raise MapError(f"no route from roadblock '{start_roadblock}' to '{goal_roadblock}' on map '{self.name}'")
        path = [goal_roadblock]
        while path[-1] != start_roadblock:
            path.append(prev[path[-1]])
        return path[::-1]

    def route_lane_path(self, route_roadblock_ids: Sequence[str], start_lane_id: str) -> List[str]:
        """Lane sequence that follows the route from a start lane as far as the route goes.

        Search is over lane successors restricted to route roadblocks; among the lane paths that
        reach the deepest route roadblock the shortest wins (ties broken by lane id, so the result
        is deterministic).

        :param route_roadblock_ids: route, in driving order.
        :param start_lane_id: lane the search starts on (normally the one under ego).
        :return: lane ids from the start lane onward.
        """
        order = {rb: i for i, rb in enumerate(route_roadblock_ids)}
        unknown = [rb for rb in route_roadblock_ids if rb not in self.roadblocks]
        if unknown:
            raise MapError(f"route names unknown roadblocks {unknown} on map '{self.name}'")
        start = self.lane(start_lane_id)
        dist = {start.id: 0.0}
        prev: Dict[str, str] = {}
        heap = [(0.0, start.id)]
        best_id, best_key = start.id, (order.get(start.roadblock_id, -1), 0.0)
        while heap:
            d, lid = heapq.heappop(heap)
            if d > dist[lid]:
                continue
            depth = order.get(self.lanes[lid].roadblock_id, -1)
            if (depth, -d) > (best_key[0], -best_key[1]):
                best_id, best_key = lid, (depth, d)
            for nxt in sorted(self.lanes[lid].successors):
                if self.lanes[nxt].roadblock_id not in order:
                    continue
                if order[self.lanes[nxt].roadblock_id] < depth:
                    continue
                cost = d + self.lanes[nxt].length
                if cost < dist.get(nxt, np.inf):
                    dist[nxt], prev[nxt] = cost, lid
                    heapq.heappush(heap, (cost, nxt))
        path = [best_id]
        while path[-1] != start.id:
            path.append(prev[path[-1]])
        return path[::-1]

    def lane_path_centerline(self, lane_ids: Sequence[str]) -> np.ndarray:
        """Concatenate lane centrelines, dropping duplicated junction points.

        :param lane_ids: consecutive lanes.
        :return: [P, 2] polyline.
        """
        parts = [self.lane(i).centerline for i in lane_ids]
        out = [parts[0]]
        for p in parts[1:]:
            out.append(p[1:] if np.linalg.norm(p[0] - out[-1][-1]) < 1e-3 else p)
        return np.concatenate(out)

    def route_centerline(self, route_roadblock_ids: Sequence[str], pose: Sequence[float] | np.ndarray) -> np.ndarray:
        """Centreline ego should follow: the route lane path from the lane best matching ``pose``.

        :param route_roadblock_ids: route.
        :param pose: (x, y, heading) of ego.
        :return: [P, 2] polyline; MapError when no route lane is near ego.
        """
        route_lanes = [lid for rb in route_roadblock_ids for lid in self.roadblock(rb).lane_ids]
        lane = self.nearest_lane(pose, candidates=route_lanes)
        if lane is None:
            raise MapError(f"no route lane near pose {tuple(np.round(pose, 2))} on map '{self.name}'")
        return self.lane_path_centerline(self.route_lane_path(route_roadblock_ids, lane.id))

    def speed_limit_at(self, points: np.ndarray) -> np.ndarray:
        """Speed limit of the lane under each point (NaN off-lane or unknown).

        :param points: [N, 2].
        :return: [N] speed limits [m/s].
        """
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        out = np.full(len(pts), np.nan)
        qi, ti = self._lane_tree.query(shapely.points(pts), predicate="intersects")
        for q, t in zip(qi, ti):
            lim = self.lanes[self._lane_ids[t]].speed_limit
            if lim is not None:
                out[q] = lim if np.isnan(out[q]) else max(out[q], lim)
        return out
