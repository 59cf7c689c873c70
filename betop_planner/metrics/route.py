"""Which lanes / lane connectors ego occupies over time, as nuPlan's metrics decide it.

Rules follow ``nuplan/planning/metrics/utils/route_extractor.py`` (``get_current_route_objects``,
``get_route_obj_with_candidates``, ``get_route``, ``remove_extra_lane_connectors``,
``get_route_simplified``, ``extract_corners_route``, ``extract_common_or_connecting_route_objs``,
``get_connecting_route_object``) and the lane-change metric that feeds the collision, TTC and
drivable-area metrics (``evaluation_metrics/common/ego_lane_change.py``).

Map semantics: nuPlan's ``Lane`` is our non-connector :class:`Lane`, its ``LaneConnector`` our
``Lane.is_connector``; ``outgoing_edges`` / ``incoming_edges`` are successors / predecessors;
``contains_point`` is strict polygon containment. Our map has no intersection layer, so
"in an intersection" is approximated by the union of lane-connector polygons.

Route objects are lists of lane indices (into :attr:`MapQueries.lane_ids`), so the sequential
rules run over precomputed containment instead of geometry.
"""

from __future__ import annotations

import weakref
from typing import Dict, List, Optional, Sequence, Set

import numpy as np
import shapely
from shapely.strtree import STRtree

from betop_planner.common.geometry import project_points
from betop_planner.maps.map_model import RoadMap

RouteObjects = List[int]

PROXIMAL_CONNECTOR_DISTANCE = 5.0  # [m] get_route keeps a previous connector this close to the pose


class MapQueries:
    """Lane-level lookups of one map, built once and cached per :class:`RoadMap`.

    :param road_map: the map.
    """

    def __init__(self, road_map: RoadMap) -> None:
        # no reference back to the map: the cache below is keyed weakly on it
        self.map_name = road_map.name
        self.drivable_area = road_map.drivable_area
        self.roadblock_polygons = {rb_id: rb.polygon for rb_id, rb in road_map.roadblocks.items()}
        for poly in self.roadblock_polygons.values():
            shapely.prepare(poly)  # a cache inside the geometry; the polygon itself is unchanged
        self.lane_ids: List[str] = list(road_map.lanes)
        self.index: Dict[str, int] = {lid: i for i, lid in enumerate(self.lane_ids)}
        lanes = [road_map.lanes[i] for i in self.lane_ids]
        self.is_connector = np.array([ln.is_connector for ln in lanes], dtype=bool)
        self.polygons = np.array([ln.polygon for ln in lanes], dtype=object)
        for poly in self.polygons:
            shapely.prepare(poly)  # speeds up the point-in-lane tests; the polygon itself is unchanged
        self.centerlines = [ln.centerline for ln in lanes]
        self.successors: List[Set[int]] = [{self.index[s] for s in ln.successors} for ln in lanes]
        self.predecessors: List[Set[int]] = [{self.index[p] for p in ln.predecessors} for ln in lanes]
        self.speed_limits: List[Optional[float]] = [ln.speed_limit for ln in lanes]
        self.roadblock_of: List[str] = [ln.roadblock_id for ln in lanes]
        self._tree = STRtree(list(self.polygons))
        connectors = [p for p, c in zip(self.polygons, self.is_connector) if c]
        self.intersection = shapely.union_all(connectors) if connectors else None
        if self.intersection is not None:
            shapely.prepare(self.intersection)

    def containing(self, points: np.ndarray) -> List[List[int]]:
        """Lanes whose polygon strictly contains each point (``contains_point``), in map order.

        :param points: [P, 2].
        :return: P sorted lists of lane indices.
        """
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        out: List[List[int]] = [[] for _ in range(len(pts))]
        if len(pts) == 0 or not self.lane_ids:
            return out
        # bounding-box candidates from the tree, then one vectorised exact test per lane polygon
        qi, ti = self._tree.query(shapely.points(pts))
        hits = np.zeros(len(qi), dtype=bool)
        for lane in np.unique(ti):
            sel = ti == lane
            p = pts[qi[sel]]
            hits[sel] = shapely.contains_xy(self.polygons[lane], p[:, 0], p[:, 1])
        qi, ti = qi[hits], ti[hits]
        order = np.lexsort((ti, qi))
        for q, t in zip(qi[order].tolist(), ti[order].tolist()):
            out[q].append(t)
        return out

    def locate(self, lanes: np.ndarray, points: np.ndarray) -> np.ndarray:
        """Arc length of each point's projection onto a lane baseline (shapely ``project``).

        :param lanes: [P] lane indices.
        :param points: [P, 2] points.
        :return: [P] stations [m].
        """
        lanes = np.asarray(lanes, dtype=np.int64)
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        out = np.zeros(len(pts))
        for lane in np.unique(lanes):
            sel = lanes == lane
            out[sel] = project_points(self.centerlines[lane], pts[sel])[0]
        return out

    def in_drivable_area(self, points: np.ndarray) -> np.ndarray:
        """:param points: [..., 2]. :return: [...] bool, strictly inside the map's drivable area."""
        pts = np.asarray(points, dtype=np.float64)
        return shapely.contains_xy(self.drivable_area, pts[..., 0], pts[..., 1])

    def in_intersection(self, points: np.ndarray) -> np.ndarray:
        """:param points: [P, 2]. :return: [P] bool, inside the intersection proxy (connector polygons)."""
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        if self.intersection is None:
            return np.zeros(len(pts), dtype=bool)
        return shapely.contains_xy(self.intersection, pts[:, 0], pts[:, 1])

    # ------------------------------------------------------------------ route_extractor rules
    def current_route_objects(self, containing: Sequence[int]) -> RouteObjects:
        """``get_current_route_objects``: the one lane holding the point, else every connector holding it.

        nuPlan raises when several lanes hold the point; the first (map order) is taken here.

        :param containing: lane indices containing the point.
        :return: route objects.
        """
        lanes = [i for i in containing if not self.is_connector[i]]
        if lanes:
            return [lanes[0]]
        return [i for i in containing if self.is_connector[i]]

    def with_candidates(self, containing: Sequence[int], candidates: RouteObjects) -> RouteObjects:
        """``get_route_obj_with_candidates``: candidates holding the point, else (one candidate) its successors.

        :param containing: lane indices containing the point.
        :param candidates: route objects of the previous pose.
        :return: route objects.
        """
        held = set(containing)
        found = [c for c in candidates if c in held]
        if not found and len(candidates) == 1:
            found = [s for s in sorted(self.successors[candidates[0]]) if s in held]
        return found

    def driven_route(self, points: np.ndarray) -> List[RouteObjects]:
        """``get_route``: route objects of each pose, with nuPlan's connector smoothing.

        :param points: [S, 2] poses (ego centre).
        :return: S route-object lists.
        """
        points = np.asarray(points, dtype=np.float64)
        if len(points) == 0:
            raise ValueError("driven_route needs at least one pose")
        containing = self.containing(points)
        in_inter = self.in_intersection(points)
        route: List[RouteObjects] = []
        curr: RouteObjects = []
        for ind in range(len(points)):
            if curr:
                curr = self.with_candidates(containing[ind], curr)
            if not curr:
                curr = self.current_route_objects(containing[ind])
                prev = route[-1] if route else []
                if ind > 1 and prev and self.is_connector[prev[0]]:
                    if (curr and self.is_connector[curr[0]]) or (not curr and in_inter[ind]):
                        pt = shapely.points(points[ind])
                        proximal = [o for o in prev if shapely.distance(self.polygons[o], pt) < PROXIMAL_CONNECTOR_DISTANCE]
                        if proximal:
                            curr = proximal
            route.append(curr)
        return self._remove_extra_lane_connectors(route)

    def _remove_extra_lane_connectors(self, route: List[RouteObjects]) -> List[RouteObjects]:
        """``remove_extra_lane_connectors``: cull multi-connector entries using what follows them."""
        rev = list(route[::-1])
        for ind in range(len(rev)):
            curr = rev[ind]  # the entry as it was before this step may overwrite it
            if ind == 0 or len(curr) <= 1:
                continue
            nxt = rev[ind - 1]
            if len(curr) > len(nxt):
                if all(o in curr for o in nxt):
                    rev[ind] = nxt
            if nxt and not self.is_connector[nxt[0]]:
                keep = [o for o in curr if o in self.predecessors[nxt[0]]]
                if keep:
                    rev[ind] = keep
        return rev[::-1]

    @staticmethod
    def simplified(route: List[RouteObjects]) -> List[RouteObjects]:
        """``get_route_simplified``: drop consecutive entries that share an object with the last kept one.

        :param route: per-pose route objects.
        :return: the ordered route objects ego went through (empty when it never was on a lane).
        """
        start = next((i for i, r in enumerate(route) if r), None)
        if start is None:
            return []
        out = [route[start]]
        for r in route[start + 1 :]:
            if r and not (set(out[-1]) & set(r)):
                out.append(r)
        return out

    def corners_route(self, corners: np.ndarray) -> List[List[RouteObjects]]:
        """``extract_corners_route``: route objects of each footprint corner over time.

        nuPlan seeds the candidate set while processing its *second* footprint (``ind == 1``); that
        is kept.

        :param corners: [S, 4, 2] footprint corners FL, RL, RR, FR.
        :return: S lists of 4 route-object lists.
        """
        corners = np.asarray(corners, dtype=np.float64)
        containing = self.containing(corners.reshape(-1, 2))
        out: List[List[RouteObjects]] = []
        cand: RouteObjects = []
        for ind in range(corners.shape[0]):
            per_corner: List[RouteObjects] = []
            nxt: RouteObjects = []
            for c in range(4):
                held = containing[ind * 4 + c]
                objs: RouteObjects = self.with_candidates(held, cand) if cand else []
                if not objs:
                    objs = self.current_route_objects(held)
                    if ind == 1:
                        cand += [o for o in objs if o not in cand]
                nxt += [o for o in objs if o not in nxt]
                per_corner.append(objs)
            out.append(per_corner)
            cand = nxt
        return out

    def common_or_connected(self, corner_objs: List[RouteObjects]) -> Optional[Set[int]]:
        """``extract_common_or_connecting_route_objs`` of one footprint.

        :param corner_objs: route objects of FL, RL, RR, FR.
        :return: empty set if all corners are off lanes, None if some are or no common/connecting
            object exists, else the common (or connecting) objects.
        """
        empty = [len(o) == 0 for o in corner_objs]
        if all(empty):
            return set()
        if any(empty):
            return None
        fl, rl, rr, fr = (set(o) for o in corner_objs)
        common = fl & rl & rr & fr
        if common:
            return common
        rr_or_out = rr | self._out(rr)
        rl_or_out = rl | self._out(rl)
        rear = (rl & rr_or_out) | (rr & rl_or_out)
        if not rear:
            return None
        fl_rr = (fl | self._in(fl)) & rr_or_out
        fr_rl = (fr | self._in(fr)) & rl_or_out
        connecting = fl_rr & fr_rl
        return connecting if connecting else None

    def in_common_or_connected(self, corners_route: List[List[RouteObjects]]) -> np.ndarray:
        """Samples where all four corners lie in common or connected lanes (``timestamps_in_common_or_connected_route_objs``).

        :param corners_route: output of :meth:`corners_route`.
        :return: [S] bool.
        """
        return np.array([bool(self.common_or_connected(c)) for c in corners_route], dtype=bool)

    def _out(self, objs: Set[int]) -> Set[int]:
        return set().union(*(self.successors[o] for o in objs)) if objs else set()

    def _in(self, objs: Set[int]) -> Set[int]:
        return set().union(*(self.predecessors[o] for o in objs)) if objs else set()


_CACHE: "weakref.WeakKeyDictionary[RoadMap, MapQueries]" = weakref.WeakKeyDictionary()


def map_queries(road_map: RoadMap) -> MapQueries:
    """:param road_map: a map. :return: its cached :class:`MapQueries` (built on first use)."""
    q = _CACHE.get(road_map)
    if q is None:
        q = MapQueries(road_map)
        _CACHE[road_map] = q
    return q
