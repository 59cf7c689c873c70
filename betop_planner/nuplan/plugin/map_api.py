"""nuPlan ``AbstractMap`` -> core :class:`RoadMap` around a point, for core planners inside nuPlan.

One query per region: lanes, lane connectors, roadblocks, roadblock connectors and crosswalks
within a radius, plus every route roadblock wherever it lies (a route must always resolve).
Regions are cached by (map name, grid cell of the centre, radius, route), so a planner that stays
near its last region reuses the map instead of rebuilding it each step.
"""

from __future__ import annotations

import dataclasses
from collections import OrderedDict
from dataclasses import dataclass
from typing import Dict, FrozenSet, List, Sequence, Tuple

import numpy as np
import shapely
from nuplan.common.actor_state.state_representation import Point2D
from nuplan.common.maps.abstract_map import AbstractMap
from nuplan.common.maps.maps_datatypes import SemanticMapLayer
from shapely.geometry import Polygon

from betop_planner.maps.map_model import DRIVABLE_AREA_BUFFER, Crosswalk, Lane, Roadblock, RoadMap, StopLine

DEFAULT_RADIUS = 200.0  # [m] region radius; covers 8 s at motorway speed with margin
DEFAULT_CELL = 50.0  # [m] cache grid: centres in one cell share a region
DEFAULT_CACHE_SIZE = 8


class MapConversionError(ValueError):
    """A nuPlan map object cannot be turned into a core map object (or a route roadblock is unknown)."""


@dataclass(frozen=True)
class MapRegion:
    """A converted region. :param road_map: the core map. :param center: [2] query centre. :param radius: [m]."""

    road_map: RoadMap
    center: np.ndarray
    radius: float

    def covers(self, point: Sequence[float], margin: float) -> bool:
        """:param point: (x, y). :param margin: [m] distance the point must keep from the region edge. :return: inside."""
        return float(np.hypot(point[0] - self.center[0], point[1] - self.center[1])) <= self.radius - margin


def _xy(path) -> np.ndarray:  # type: ignore[no-untyped-def]
    """:return: [P, 2] points of a nuPlan polyline map object."""
    return np.asarray([[p.x, p.y] for p in path.discrete_path], dtype=np.float64)


def _polygon_points(polygon: Polygon) -> np.ndarray:
    return np.asarray(polygon.exterior.coords, dtype=np.float64)[:-1]


def build_road_map(map_api: AbstractMap, center: Sequence[float], radius: float, route_roadblock_ids: Sequence[str] = ()) -> RoadMap:
    """Convert the part of a nuPlan map around a point (and the route) into a core RoadMap.

    :param map_api: nuPlan map.
    :param center: (x, y) query centre.
    :param radius: [m] query radius.
    :param route_roadblock_ids: roadblock / roadblock-connector ids always included.
    :return: the core map; object ids are nuPlan's.
    """
    layers = [
        SemanticMapLayer.ROADBLOCK,
        SemanticMapLayer.ROADBLOCK_CONNECTOR,
        SemanticMapLayer.LANE,
        SemanticMapLayer.LANE_CONNECTOR,
        SemanticMapLayer.CROSSWALK,
    ]
    found = map_api.get_proximal_map_objects(Point2D(float(center[0]), float(center[1])), float(radius), layers)
    blocks: Dict[str, object] = {}
    for rb in found[SemanticMapLayer.ROADBLOCK] + found[SemanticMapLayer.ROADBLOCK_CONNECTOR]:
        blocks[rb.id] = rb
    for lane in found[SemanticMapLayer.LANE] + found[SemanticMapLayer.LANE_CONNECTOR]:
        if lane.get_roadblock_id() not in blocks:
            blocks[lane.get_roadblock_id()] = lane.parent
    for rb_id in route_roadblock_ids:
        if rb_id in blocks:
            continue
        obj = map_api.get_map_object(rb_id, SemanticMapLayer.ROADBLOCK) or map_api.get_map_object(rb_id, SemanticMapLayer.ROADBLOCK_CONNECTOR)
        if obj is None:
            raise MapConversionError(f"route roadblock '{rb_id}' is on neither layer of map '{map_api.map_name}'")
        blocks[rb_id] = obj

    edges: Dict[str, object] = {}
    for rb in blocks.values():
        for lane in rb.interior_edges:
            edges[lane.id] = lane
    lanes: List[Lane] = []
    stop_lines: List[StopLine] = []
    for lane in edges.values():
        is_conn = lane.get_roadblock_id() in blocks and "Connector" in type(blocks[lane.get_roadblock_id()]).__name__
        left = right = None
        if not is_conn:
            adj_l, adj_r = lane.adjacent_edges
            left = adj_l.id if adj_l is not None and adj_l.id in edges else None
            right = adj_r.id if adj_r is not None and adj_r.id in edges else None
        has_tl = bool(is_conn and lane.has_traffic_lights())
        lanes.append(
            Lane(
                id=lane.id,
                roadblock_id=lane.get_roadblock_id(),
                centerline=_xy(lane.baseline_path),
                left_boundary=_xy(lane.left_boundary),
                right_boundary=_xy(lane.right_boundary),
                speed_limit=lane.speed_limit_mps,
                predecessors=tuple(e.id for e in lane.incoming_edges if e.id in edges),
                successors=tuple(e.id for e in lane.outgoing_edges if e.id in edges),
                is_connector=is_conn,
                left_neighbor=left,
                right_neighbor=right,
                has_traffic_light=has_tl,
            )
        )
        if has_tl:
            for sl in lane.stop_lines:
                sid = sl.id if all(s.id != sl.id for s in stop_lines) else f"{sl.id}:{lane.id}"
                stop_lines.append(StopLine(sid, _polygon_points(sl.polygon), lane.id, "traffic_light"))

    roadblocks = []
    for rb_id, rb in blocks.items():
        members = [e for e in rb.interior_edges]
        if "Connector" not in type(rb).__name__:
            members.sort(key=lambda e: getattr(e, "index", 0))
        roadblocks.append(
            Roadblock(
                id=rb_id,
                lane_ids=tuple(e.id for e in members),
                is_connector="Connector" in type(rb).__name__,
                predecessors=tuple(e.id for e in rb.incoming_edges if e.id in blocks),
                successors=tuple(e.id for e in rb.outgoing_edges if e.id in blocks),
                polygon=rb.polygon,
            )
        )
    crosswalks = [Crosswalk(c.id, _polygon_points(c.polygon)) for c in found[SemanticMapLayer.CROSSWALK]]
    lanes, roadblocks = _merge_bridges(lanes, roadblocks, bridge_roadblock_ids(map_api))
    surfaces = _drivable_surfaces(map_api, center, radius)
    # nuPlan's DRIVABLE_AREA layer is the finished surface its metrics judge (for a synthetic map, the
    # core map's area, buffered once already): buffer it again and the planner sees a wider road
    return RoadMap(map_api.map_name, lanes, roadblocks, crosswalks, stop_lines, surfaces, drivable_buffer=0.0 if surfaces else DRIVABLE_AREA_BUFFER)


def bridge_roadblock_ids(map_api: AbstractMap) -> FrozenSet[str]:
    """The bridge roadblock connectors of a synthetic map served by our in-memory maps DB.

    nuPlan joins lanes only through connectors, so the maps DB cuts the tail of a lane that links
    straight to the next lane into a *bridge* connector (``maps_db``). Rebuilt as is, that lane is
    shorter than the core map's, its map segments fall elsewhere and BeTop's map features differ.

    :param map_api: a nuPlan map.
    :return: fids of its bridge roadblock connectors (empty for every other map, nuPlan's included).
    """
    from betop_planner.nuplan.world.maps_db import InMemoryMapsDB

    db = getattr(map_api, "_maps_db", None)
    if not isinstance(db, InMemoryMapsDB):
        return frozenset()
    layers = db.map_layers(map_api.map_name)
    return frozenset(layers.fid_of[rbc] for rbc in layers.bridges.values())


def _merge_bridges(lanes: List[Lane], roadblocks: List[Roadblock], bridges: FrozenSet[str]) -> Tuple[List[Lane], List[Roadblock]]:
    """Put each bridge connector back onto the lane it was cut from, as the core map has it.

    :param lanes: the region's lanes and connectors (nuPlan ids).
    :param roadblocks: the region's roadblocks and connectors.
    :param bridges: bridge roadblock connector ids (see :func:`bridge_roadblock_ids`).
    :return: (lanes, roadblocks) without the bridges whose source lane is in the region.
    """
    if not bridges:
        return lanes, roadblocks
    by_id = {ln.id: ln for ln in lanes}
    rb_of = {ln.id: ln.roadblock_id for ln in lanes}
    merged: Dict[str, str] = {}  # bridge lane -> the lane it extends
    for bridge in [ln for ln in lanes if ln.roadblock_id in bridges]:
        if len(bridge.predecessors) != 1 or bridge.predecessors[0] not in by_id:
            continue  # its source lane is outside the region: keep the stub
        src = by_id[bridge.predecessors[0]]
        succ = tuple(s for b in src.successors for s in ((bridge.successors) if b == bridge.id else (b,)))
        by_id[src.id] = dataclasses.replace(
            src,
            centerline=np.concatenate([src.centerline, bridge.centerline[1:]]),
            left_boundary=np.concatenate([src.left_boundary, bridge.left_boundary[1:]]),
            right_boundary=np.concatenate([src.right_boundary, bridge.right_boundary[1:]]),
            successors=succ,
        )
        merged[bridge.id] = src.id
        del by_id[bridge.id]
    for lid, ln in list(by_id.items()):
        if any(p in merged for p in ln.predecessors):
            by_id[lid] = dataclasses.replace(ln, predecessors=tuple(merged.get(p, p) for p in ln.predecessors))
    gone = {rb.id for rb in roadblocks if rb.id in bridges and all(lane in merged for lane in rb.lane_ids)}
    grown = {rb_of[src] for src in merged.values()}
    out_rbs = []
    for rb in roadblocks:
        if rb.id in gone:
            continue
        after = {b: next((rbb.successors for rbb in roadblocks if rbb.id == b), ()) for b in rb.successors if b in gone}
        before = {b: next((rbb.predecessors for rbb in roadblocks if rbb.id == b), ()) for b in rb.predecessors if b in gone}
        out_rbs.append(
            dataclasses.replace(
                rb,
                successors=tuple(dict.fromkeys(s for b in rb.successors for s in after.get(b, (b,)))),
                predecessors=tuple(dict.fromkeys(p for b in rb.predecessors for p in before.get(b, (b,)))),
                polygon=None if rb.id in grown else rb.polygon,  # the union of its (now longer) lanes
            )
        )
    return list(by_id.values()), out_rbs


def _drivable_surfaces(map_api: AbstractMap, center: Sequence[float], radius: float) -> List[np.ndarray]:
    """Drivable polygons beyond the roadblocks (shoulders, car parks, intersections) near the centre.

    nuPlan's metrics judge drivable-area compliance on the DRIVABLE_AREA layer (road segments,
    intersections, generic drivable areas, car parks); the public AbstractMap exposes it only
    through NuPlanMap's layer accessor, so maps without it contribute nothing here.
    """
    getter = getattr(map_api, "_get_vector_map_layer", None)
    if getter is None:
        return []
    surfaces = getter(SemanticMapLayer.DRIVABLE_AREA)
    patch = Point2D(float(center[0]), float(center[1]))
    near = surfaces[surfaces.geometry.distance(shapely.Point(patch.x, patch.y)) <= radius]
    out: List[np.ndarray] = []
    for geom in near.geometry:
        for part in getattr(geom, "geoms", [geom]):
            if part.geom_type == "Polygon" and part.area > 0:
                out.append(_polygon_points(part))
    return out


class RoadMapCache:
    """Converted regions keyed by (map name, centre cell, radius, route), least recently used dropped.

    :param radius: [m] region radius.
    :param cell: [m] grid cell for the cache key.
    :param max_size: regions kept.
    """

    def __init__(self, radius: float = DEFAULT_RADIUS, cell: float = DEFAULT_CELL, max_size: int = DEFAULT_CACHE_SIZE) -> None:
        if radius <= 0 or cell <= 0 or max_size < 1:
            raise ValueError(f"RoadMapCache needs radius > 0, cell > 0, max_size >= 1; got {radius}, {cell}, {max_size}")
        self.radius = float(radius)
        self.cell = float(cell)
        self.max_size = int(max_size)
        self._regions: "OrderedDict[Tuple, MapRegion]" = OrderedDict()
        self.num_builds = 0

    def region(self, map_api: AbstractMap, center: Sequence[float], route_roadblock_ids: Sequence[str] = ()) -> MapRegion:
        """:param map_api: nuPlan map. :param center: (x, y). :param route_roadblock_ids: route. :return: the region (cached)."""
        cx, cy = (int(np.floor(float(c) / self.cell)) for c in center[:2])
        key = (map_api.map_name, cx, cy, self.radius, tuple(route_roadblock_ids))
        if key in self._regions:
            self._regions.move_to_end(key)
            return self._regions[key]
        snapped = np.array([(cx + 0.5) * self.cell, (cy + 0.5) * self.cell])
        region = MapRegion(build_road_map(map_api, snapped, self.radius, route_roadblock_ids), snapped, self.radius)
        self.num_builds += 1
        self._regions[key] = region
        if len(self._regions) > self.max_size:
            self._regions.popitem(last=False)
        return region
