"""An in-memory ``IMapsDB`` that serves a core :class:`RoadMap` in the GPKG layer schema that the
devkit's ``NuPlanMap`` reads, so nuPlan's simulator, observations and metrics run on synthetic maps.

Two facts of nuPlan's schema shape the conversion:

- map object ids are integers (``NuPlanMap`` calls ``int(lane_id)``), so every core id gets an
  integer fid; :class:`MapLayers` keeps the table both ways;
- lanes connect only through lane connectors (a lane's successors are the connectors whose
  ``exit_lane_fid`` is the lane). Where the core map links a lane directly to a lane (a straight
  road cut into segments), the last :data:`BRIDGE_LENGTH` metres of the predecessor become a
  *bridge* connector inside a bridge roadblock connector, and routes get the bridge inserted.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import geopandas as gpd
import numpy as np
import shapely
from nuplan.common.maps.maps_datatypes import StopLineType
from nuplan.common.maps.nuplan_map.nuplan_map import NuPlanMap
from nuplan.database.maps_db.imapsdb import IMapsDB
from nuplan.database.maps_db.layer import MapLayer
from shapely.geometry import LineString, Polygon

from betop_planner.maps.bridges import BRIDGE_LENGTH, BRIDGE_SUFFIX, split_direct_links  # noqa: F401 (re-exported)
from betop_planner.maps.map_model import Lane, MapError, RoadMap

MAPS_DB_VERSION = "betop-synthetic-1"
# GPKG maps hold NaN where a baseline belongs to the other kind of object; the devkit casts the column
# to int before comparing, which warns on NaN, so a sentinel that matches no fid stands in for it
_NO_FID = -1
_BOUNDARY_TYPE_DEFAULT = 2  # nuPlan's "standard" boundary type; nothing in the simulation path reads it

#: Every vector layer NuPlanMap may load; a maps DB missing one of them is rejected.
REQUIRED_LAYERS: Tuple[str, ...] = (
    "lanes_polygons",
    "baseline_paths",
    "boundaries",
    "lane_connectors",
    "gen_lane_connectors_scaled_width_polygons",
    "lane_groups_polygons",
    "lane_group_connectors",
    "intersections",
    "stop_polygons",
    "crosswalks",
    "walkways",
    "carpark_areas",
    "road_segments",
    "generic_drivable_areas",
)

_STOP_TYPES = {
    "traffic_light": StopLineType.TRAFFIC_LIGHT,
    "stop_sign": StopLineType.STOP_SIGN,
    "yield": StopLineType.YIELD,
}


class MapsDBError(ValueError):
    """A maps DB query names a map or layer it does not hold, or a map cannot be expressed."""


@dataclass(frozen=True)
class MapLayers:
    """A core map in nuPlan's vector-layer schema plus the id tables between the two.

    :param map_name: unique name (core map name + a digest of its geometry).
    :param layers: layer name -> GeoDataFrame indexed by fid string (with a mirrored ``fid`` column).
    :param fid_of: core id -> fid string (lanes, connectors, roadblocks, stop lines, crosswalks).
    :param core_id_of: fid string -> core id (bridge objects map to their generated ids).
    :param bridges: (roadblock a, roadblock b) -> bridge roadblock connector core id.
    :param connector_groups: core roadblock connector id joining several roadblocks ->
        {(from roadblock, to roadblock): core id of the nuPlan roadblock connector for that pair}.
    """

    map_name: str
    layers: Dict[str, gpd.GeoDataFrame]
    fid_of: Dict[str, str]
    core_id_of: Dict[str, str]
    bridges: Dict[Tuple[str, str], str] = field(default_factory=dict)
    connector_groups: Dict[str, Dict[Tuple[str, str], str]] = field(default_factory=dict)

    def fid(self, core_id: str) -> str:
        """:param core_id: id of a core map object. :return: its fid; MapsDBError when unknown."""
        try:
            return self.fid_of[core_id]
        except KeyError:
            raise MapsDBError(f"map '{self.map_name}' has no object with core id '{core_id}'") from None

    def expand_route(self, route_roadblock_ids: Sequence[str]) -> List[str]:
        """Translate a core route to fids, inserting bridge connectors between directly linked roadblocks.

        A core roadblock connector served as several (one per (from, to) pair) enters the route as
        the pair the route drives through, followed by its other pairs: the core route names the
        whole connector, so every lane connector in it is on the route for a planner inside nuPlan
        too (BeTop's map features flag on-route lanes; with one pair only, the others' flags flipped).

        :param route_roadblock_ids: core roadblock / roadblock-connector ids in driving order.
        :return: fid strings in driving order (a split connector's other pairs right after its driven one).
        """
        unknown = [rb for rb in route_roadblock_ids if rb not in self.fid_of]
        if unknown:
            raise MapsDBError(f"route names unknown roadblocks {unknown} on map '{self.map_name}'")
        out: List[str] = []
        n = len(route_roadblock_ids)
        for k, rb in enumerate(route_roadblock_ids):
            prev = route_roadblock_ids[k - 1] if k > 0 else None
            nxt = route_roadblock_ids[k + 1] if k + 1 < n else None
            if prev is not None and (prev, rb) in self.bridges:
                out.append(self.fid_of[self.bridges[(prev, rb)]])
            groups = self.connector_groups.get(rb)
            if groups:
                match = [g for (a, b), g in sorted(groups.items()) if a in (prev, None) or b in (nxt, None)]
                exact = [g for (a, b), g in sorted(groups.items()) if (prev is None or a == prev) and (nxt is None or b == nxt)]
                driven = (exact or match or sorted(groups.values()))[0]
                out.append(self.fid_of[driven])
                out.extend(self.fid_of[g] for g in sorted(groups.values()) if g != driven)
            else:
                out.append(self.fid_of[rb])
        return out

    def core_route(self, route_fids: Sequence[str]) -> List[str]:
        """Inverse of :meth:`expand_route`: fids -> core ids, bridges dropped.

        :param route_fids: fid strings.
        :return: core roadblock ids.
        """
        bridge_ids = set(self.bridges.values())
        group_owner = {g: rb for rb, groups in self.connector_groups.items() for g in groups.values()}
        out = []
        for f in route_fids:
            if f not in self.core_id_of:
                raise MapsDBError(f"route names unknown roadblock fid '{f}' on map '{self.map_name}'")
            core = self.core_id_of[f]
            if core not in bridge_ids:
                owner = group_owner.get(core, core)
                if not out or out[-1] != owner:  # a split connector's pairs are one core connector
                    out.append(owner)
        return out


def _frame(rows: List[Dict[str, object]], geometries: List[object], columns: Sequence[str]) -> gpd.GeoDataFrame:
    """:return: a GeoDataFrame indexed by the rows' fid strings, ``fid`` mirrored as a column (as GPKGMapsDB does)."""
    data = {c: [r[c] for r in rows] for c in columns}
    fids = [str(r["fid"]) for r in rows]
    data["fid"] = fids
    frame = gpd.GeoDataFrame(data, geometry=gpd.GeoSeries(geometries, dtype="geometry") if geometries else gpd.GeoSeries([], dtype="geometry"))
    frame.index = fids
    return frame


def _map_digest(road_map: RoadMap) -> str:
    """:return: 8 hex digits over the lane geometry, so two seeds of one map type get distinct names."""
    h = hashlib.sha1()
    for lid in sorted(road_map.lanes):
        h.update(lid.encode())
        h.update(np.ascontiguousarray(np.round(road_map.lanes[lid].centerline, 3)).tobytes())
    return h.hexdigest()[:8]


def synthetic_map_name(road_map: RoadMap) -> str:
    """:param road_map: core map. :return: the name its maps DB entry gets."""
    return f"{road_map.name}-{_map_digest(road_map)}"


def _split_merge_connectors(road_map: RoadMap) -> Tuple[Dict[str, Dict[Tuple[str, str], str]], Dict[str, str]]:
    """A roadblock connector joining several roadblocks (a merge) becomes one per (from, to) pair, as
    nuPlan's lane group connectors join exactly one lane group to one.

    :param road_map: the core map.
    :return: roadblock connector id -> (from, to) -> group id, and lane connector id -> its group id.
    """
    connector_groups: Dict[str, Dict[Tuple[str, str], str]] = {}
    group_of_lane: Dict[str, str] = {}
    for rb in road_map.roadblocks.values():
        if not rb.is_connector:
            continue
        pairs: Dict[Tuple[str, str], List[str]] = {}
        for lid in rb.lane_ids:
            ln = road_map.lanes[lid]
            if len(ln.predecessors) != 1 or len(ln.successors) != 1:
                raise MapsDBError(
                    f"lane connector '{lid}' has {len(ln.predecessors)} predecessors and "
                    f"{len(ln.successors)} successors; nuPlan's schema needs exactly one of each"
                )
            pair = (road_map.lanes[ln.predecessors[0]].roadblock_id, road_map.lanes[ln.successors[0]].roadblock_id)
            pairs.setdefault(pair, []).append(lid)
        if len(pairs) > 1:
            connector_groups[rb.id] = {}
            for k, (pair, lids) in enumerate(sorted(pairs.items())):
                gid = rb.id if k == 0 else f"{rb.id}@{pair[0]}>{pair[1]}"
                connector_groups[rb.id][pair] = gid
                for lid in lids:
                    group_of_lane[lid] = gid
    return connector_groups, group_of_lane


def _assign_fids(
    road_map: RoadMap,
    lanes: Dict[str, Lane],
    bridge_lanes: Dict[str, Lane],
    bridge_members: Dict[str, List[str]],
    connector_groups: Dict[str, Dict[Tuple[str, str], str]],
) -> Dict[str, str]:
    """Integer fids for every map object, in a deterministic order.

    :return: core id -> fid (a decimal string, as GPKG maps have).
    """
    fid_of: Dict[str, str] = {}

    def assign(core_id: str) -> str:
        if core_id not in fid_of:
            fid_of[core_id] = str(len(fid_of) + 1)
        return fid_of[core_id]

    for rb_id in road_map.roadblocks:
        assign(rb_id)
    for groups in connector_groups.values():
        for gid in sorted(groups.values()):
            assign(gid)
    for rbc_id in bridge_members:
        assign(rbc_id)
    for lid in list(lanes) + list(bridge_lanes):
        assign(lid)
    for sid in road_map.stop_lines:
        assign(sid)
    for cid in road_map.crosswalks:
        assign(cid)
    return fid_of


def _intersections(road_map: RoadMap, fresh: Callable[[], str]) -> Tuple[List[object], List[str], Dict[str, float]]:
    """Intersections: connected groups of (non-bridge) roadblock connectors.

    :param road_map: the core map.
    :param fresh: the next unused fid.
    :return: intersection polygons, their fids, roadblock connector id -> its intersection fid (NaN: none).
    """
    conn_rbs = [rb for rb in road_map.roadblocks.values() if rb.is_connector]
    inter_polys = list(getattr(shapely.union_all([rb.polygon for rb in conn_rbs]), "geoms", [])) if conn_rbs else []
    if conn_rbs and not inter_polys:
        inter_polys = [shapely.union_all([rb.polygon for rb in conn_rbs])]
    inter_fids = [fresh() for _ in inter_polys]
    inter_of_rb: Dict[str, float] = {}
    for rb in conn_rbs:
        rp = rb.polygon.representative_point()
        hit = [f for f, p in zip(inter_fids, inter_polys) if p.buffer(1e-6).contains(rp)]
        inter_of_rb[rb.id] = float(hit[0]) if hit else np.nan
    return inter_polys, inter_fids, inter_of_rb


def _stop_line_rows(road_map: RoadMap, fid_of: Dict[str, str]) -> Tuple[List[Dict[str, object]], List[Polygon], Dict[str, List[str]]]:
    """Stop lines (traffic-light ones are what lane connectors point at).

    :return: stop polygon rows and geometries, lane connector id -> its traffic-light stop line fids.
    """
    tl_stops: Dict[str, List[str]] = {}
    stop_rows, stop_geoms = [], []
    for s in road_map.stop_lines.values():
        stop_rows.append({"fid": fid_of[s.id], "stop_polygon_type_fid": int(_STOP_TYPES[s.kind]), "lane_fid": int(fid_of[s.lane_id])})
        stop_geoms.append(Polygon(s.polygon))
        if s.kind == "traffic_light":
            tl_stops.setdefault(s.lane_id, []).append(fid_of[s.id])
    return stop_rows, stop_geoms, tl_stops


def _lane_rows(
    road_map: RoadMap,
    lanes: Dict[str, Lane],
    bridge_lanes: Dict[str, Lane],
    bridge_links: Dict[str, Tuple[str, str]],
    group_of_lane: Dict[str, str],
    fid_of: Dict[str, str],
    tl_stops: Dict[str, List[str]],
    fresh: Callable[[], str],
) -> Tuple[
    List[Dict[str, object]],
    List[object],
    List[Dict[str, object]],
    List[object],
    List[Dict[str, object]],
    List[object],
    List[Dict[str, object]],
    List[object],
    List[Dict[str, object]],
    List[object],
]:
    """Lanes, lane connectors, their baselines and boundaries.

    :return: rows and geometries of lanes_polygons, lane_connectors,
        gen_lane_connectors_scaled_width_polygons, baseline_paths and boundaries.
    """
    lane_rows, lane_geoms, conn_rows, conn_geoms, cpoly_rows, cpoly_geoms = [], [], [], [], [], []
    base_rows, base_geoms, bnd_rows, bnd_geoms = [], [], [], []
    all_lanes = {**lanes, **bridge_lanes}
    rb_lane_ids: Dict[str, List[str]] = {rb.id: list(rb.lane_ids) for rb in road_map.roadblocks.values()}
    for lane in all_lanes.values():
        fid = fid_of[lane.id]
        left_fid, right_fid = fresh(), fresh()
        for bfid, line in ((left_fid, lane.left_boundary), (right_fid, lane.right_boundary)):
            bnd_rows.append({"fid": bfid, "boundary_type_fid": _BOUNDARY_TYPE_DEFAULT})
            bnd_geoms.append(LineString(line))
        speed = float(lane.speed_limit) if lane.speed_limit is not None else np.nan
        base_geoms.append(LineString(lane.centerline))
        if not lane.is_connector:
            order = rb_lane_ids[lane.roadblock_id]
            lane_rows.append(
                {
                    "fid": fid,
                    "lane_fid": int(fid),
                    "lane_group_fid": int(fid_of[lane.roadblock_id]),
                    "lane_index": order.index(lane.id),
                    "speed_limit_mps": speed,
                    "left_boundary_fid": int(left_fid),
                    "right_boundary_fid": int(right_fid),
                }
            )
            lane_geoms.append(lane.polygon)
            base_rows.append({"fid": fresh(), "lane_fid": int(fid), "lane_connector_fid": _NO_FID})
            continue
        if lane.id in bridge_links:
            src, dst = bridge_links[lane.id]
        else:
            if len(lane.predecessors) != 1 or len(lane.successors) != 1:
                raise MapsDBError(
                    f"lane connector '{lane.id}' has {len(lane.predecessors)} predecessors and "
                    f"{len(lane.successors)} successors; nuPlan's schema needs exactly one of each"
                )
            src, dst = lane.predecessors[0], lane.successors[0]
        conn_rows.append(
            {
                "fid": fid,
                "exit_lane_fid": int(fid_of[src]),
                "entry_lane_fid": int(fid_of[dst]),
                "lane_group_connector_fid": int(fid_of[group_of_lane.get(lane.id, lane.roadblock_id)]),
                "speed_limit_mps": speed,
                "traffic_light_stop_line_fids": ",".join(tl_stops.get(lane.id, [])) if lane.has_traffic_light else "",
            }
        )
        conn_geoms.append(lane.polygon)
        cpoly_rows.append(
            {
                "fid": fresh(),
                "lane_connector_fid": int(fid),
                "left_boundary_fid": int(left_fid),
                "right_boundary_fid": int(right_fid),
            }
        )
        cpoly_geoms.append(lane.polygon)
        base_rows.append({"fid": fresh(), "lane_fid": _NO_FID, "lane_connector_fid": int(fid)})
    return lane_rows, lane_geoms, conn_rows, conn_geoms, cpoly_rows, cpoly_geoms, base_rows, base_geoms, bnd_rows, bnd_geoms


def _lane_group_rows(
    road_map: RoadMap,
    lanes: Dict[str, Lane],
    bridge_lanes: Dict[str, Lane],
    bridges: Dict[Tuple[str, str], str],
    bridge_members: Dict[str, List[str]],
    connector_groups: Dict[str, Dict[Tuple[str, str], str]],
    group_of_lane: Dict[str, str],
    fid_of: Dict[str, str],
    inter_of_rb: Dict[str, float],
) -> Tuple[List[Dict[str, object]], List[object], List[Dict[str, object]], List[object]]:
    """Roadblocks (lane groups) and roadblock connectors (lane group connectors).

    :return: rows and geometries of lane_groups_polygons and lane_group_connectors.
    """
    group_rows, group_geoms, gconn_rows, gconn_geoms = [], [], [], []
    for rb in road_map.roadblocks.values():
        if not rb.is_connector:
            group_rows.append({"fid": fid_of[rb.id]})
            group_geoms.append(shapely.union_all([lanes[i].polygon for i in rb.lane_ids]) if rb.lane_ids else rb.polygon)
            continue
        groups = connector_groups.get(rb.id)
        if groups is None:
            if len(rb.predecessors) != 1 or len(rb.successors) != 1:
                raise MapsDBError(
                    f"roadblock connector '{rb.id}' joins {list(rb.predecessors)} to {list(rb.successors)}; "
                    "nuPlan's schema needs exactly one roadblock on each side"
                )
            groups = {(rb.predecessors[0], rb.successors[0]): rb.id}
        for (a, b), gid in sorted(groups.items()):
            members = [lid for lid in rb.lane_ids if group_of_lane.get(lid, rb.id) == gid]
            gconn_rows.append(
                {
                    "fid": fid_of[gid],
                    "from_lane_group_fid": int(fid_of[a]),
                    "to_lane_group_fid": int(fid_of[b]),
                    "intersection_fid": inter_of_rb[rb.id],
                }
            )
            gconn_geoms.append(shapely.union_all([road_map.lanes[i].polygon for i in members]))
    for (a, b), rbc_id in bridges.items():
        gconn_rows.append(
            {
                "fid": fid_of[rbc_id],
                "from_lane_group_fid": int(fid_of[a]),
                "to_lane_group_fid": int(fid_of[b]),
                "intersection_fid": np.nan,
            }
        )
        gconn_geoms.append(shapely.union_all([bridge_lanes[i].polygon for i in bridge_members[rbc_id]]))
    return group_rows, group_geoms, gconn_rows, gconn_geoms


def build_map_layers(road_map: RoadMap) -> MapLayers:
    """Convert a core map into nuPlan's vector layers.

    :param road_map: the core map.
    :return: layers and id tables.
    """
    # ---- split lanes that link directly to lanes: their tail becomes a bridge connector
    try:
        split = split_direct_links(road_map)
    except MapError as err:  # one error type for every map the schema cannot hold
        raise MapsDBError(str(err)) from None
    lanes, bridge_lanes, bridge_links = split.lanes, split.bridge_lanes, split.bridge_links
    bridges, bridge_members = split.bridges, split.bridge_members
    connector_groups, group_of_lane = _split_merge_connectors(road_map)
    fid_of = _assign_fids(road_map, lanes, bridge_lanes, bridge_members, connector_groups)

    next_fid = [len(fid_of) + 1]

    def fresh() -> str:
        value = str(next_fid[0])
        next_fid[0] += 1
        return value

    # the fresh fids are handed out in this order: intersections, then lane boundaries / baselines, then drivable surface
    inter_polys, inter_fids, inter_of_rb = _intersections(road_map, fresh)
    stop_rows, stop_geoms, tl_stops = _stop_line_rows(road_map, fid_of)
    lane_rows, lane_geoms, conn_rows, conn_geoms, cpoly_rows, cpoly_geoms, base_rows, base_geoms, bnd_rows, bnd_geoms = _lane_rows(
        road_map, lanes, bridge_lanes, bridge_links, group_of_lane, fid_of, tl_stops, fresh
    )
    group_rows, group_geoms, gconn_rows, gconn_geoms = _lane_group_rows(
        road_map, lanes, bridge_lanes, bridges, bridge_members, connector_groups, group_of_lane, fid_of, inter_of_rb
    )

    # ---- drivable surface: exactly the core map's drivable area (road segments + intersections)
    pieces = list(getattr(road_map.drivable_area, "geoms", [road_map.drivable_area]))
    seg_rows = [{"fid": fresh()} for _ in pieces]
    inter_rows = [{"fid": f, "intersection_type_fid": 0} for f in inter_fids]
    cw_rows = [{"fid": fid_of[c.id]} for c in road_map.crosswalks.values()]
    cw_geoms = [Polygon(c.polygon) for c in road_map.crosswalks.values()]
    extra = road_map.extra_drivable_areas
    gda_rows = [{"fid": fresh()} for _ in extra]

    layers = {
        "lanes_polygons": _frame(
            lane_rows,
            lane_geoms,
            ["lane_fid", "lane_group_fid", "lane_index", "speed_limit_mps", "left_boundary_fid", "right_boundary_fid"],
        ),
        "baseline_paths": _frame(base_rows, base_geoms, ["lane_fid", "lane_connector_fid"]),
        "boundaries": _frame(bnd_rows, bnd_geoms, ["boundary_type_fid"]),
        "lane_connectors": _frame(
            conn_rows,
            conn_geoms,
            ["exit_lane_fid", "entry_lane_fid", "lane_group_connector_fid", "speed_limit_mps", "traffic_light_stop_line_fids"],
        ),
        "gen_lane_connectors_scaled_width_polygons": _frame(
            cpoly_rows, cpoly_geoms, ["lane_connector_fid", "left_boundary_fid", "right_boundary_fid"]
        ),
        "lane_groups_polygons": _frame(group_rows, group_geoms, []),
        "lane_group_connectors": _frame(gconn_rows, gconn_geoms, ["from_lane_group_fid", "to_lane_group_fid", "intersection_fid"]),
        "intersections": _frame(inter_rows, inter_polys, ["intersection_type_fid"]),
        "stop_polygons": _frame(stop_rows, stop_geoms, ["stop_polygon_type_fid", "lane_fid"]),
        "crosswalks": _frame(cw_rows, cw_geoms, []),
        "walkways": _frame([], [], []),
        "carpark_areas": _frame([], [], []),
        "road_segments": _frame(seg_rows, pieces, []),
        "generic_drivable_areas": _frame(gda_rows, list(extra), []),
    }
    core_id_of = {f: c for c, f in fid_of.items()}
    return MapLayers(synthetic_map_name(road_map), layers, fid_of, core_id_of, bridges, connector_groups)


class InMemoryMapsDB(IMapsDB):
    """Maps DB serving registered :class:`MapLayers` by map name (vector layers only).

    :param maps: layers to register at construction.
    """

    def __init__(self, maps: Sequence[MapLayers] = ()) -> None:
        self._maps: Dict[str, MapLayers] = {}
        for m in maps:
            self.register(m)

    def register(self, layers: MapLayers) -> None:
        """Add a map; a map lacking one of :data:`REQUIRED_LAYERS` is refused.

        :param layers: the map's layers.
        """
        missing = [name for name in REQUIRED_LAYERS if name not in layers.layers]
        if missing:
            raise MapsDBError(f"map '{layers.map_name}' lacks the vector layers {missing}")
        self._maps[layers.map_name] = layers

    def map_layers(self, location: str) -> MapLayers:
        """:param location: map name. :return: its layers and id tables; MapsDBError when unknown."""
        try:
            return self._maps[location]
        except KeyError:
            raise MapsDBError(f"maps DB holds no map '{location}'; registered: {sorted(self._maps)}") from None

    def load_vector_layer(self, location: str, layer_name: str) -> gpd.geodataframe:
        """Inherited, see superclass. Returns the stored frame itself: NuPlanMap caches and never writes it."""
        layers = self.map_layers(location).layers
        if layer_name not in layers:
            raise MapsDBError(f"map '{location}' has no vector layer '{layer_name}'; it has {sorted(layers)}")
        return layers[layer_name]

    def vector_layer_names(self, location: str) -> Sequence[str]:
        """Inherited, see superclass."""
        return sorted(self.map_layers(location).layers)

    def load_layer(self, location: str, layer_name: str) -> MapLayer:
        """Raster layers are not synthesised: say so instead of returning an empty raster."""
        raise MapsDBError(f"the in-memory maps DB has no raster layers (asked for '{layer_name}' of '{location}')")

    def layer_names(self, location: str) -> Sequence[str]:
        """Inherited, see superclass: no raster layers."""
        self.map_layers(location)
        return []

    def purge_cache(self) -> None:
        """Inherited, see superclass: nothing is cached on disk."""

    def get_version(self, location: str) -> str:
        """Inherited, see superclass."""
        self.map_layers(location)
        return MAPS_DB_VERSION

    def get_map_version(self) -> str:
        """Inherited, see superclass."""
        return MAPS_DB_VERSION


def nuplan_map_from_road_map(road_map: RoadMap, maps_db: Optional[InMemoryMapsDB] = None) -> Tuple[NuPlanMap, MapLayers]:
    """Register a core map in a maps DB and open it as the devkit's ``NuPlanMap``.

    :param road_map: core map.
    :param maps_db: DB to register in (a fresh one when None).
    :return: (NuPlanMap, MapLayers).
    """
    layers = build_map_layers(road_map)
    db = maps_db if maps_db is not None else InMemoryMapsDB()
    db.register(layers)
    return NuPlanMap(db, layers.map_name), layers


__all__ = [
    "BRIDGE_LENGTH",
    "InMemoryMapsDB",
    "MapLayers",
    "MapsDBError",
    "REQUIRED_LAYERS",
    "build_map_layers",
    "nuplan_map_from_road_map",
    "synthetic_map_name",
]
