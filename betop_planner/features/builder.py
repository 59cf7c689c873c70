"""Scene -> fixed-size numpy features in the ego frame, and the training targets and labels.

Conventions (see :mod:`betop_planner.features.spec` for keys and shapes):

- Frame: ego's rear axle at the present step (x forward, y left); headings relative to ego's.
- Agents: slot 0 is ego with only its present step valid (pose (0, 0, 0) = its rear axle,
  body-frame velocity, Pacifica size); its history slots are masked and zero, as the paper does
  against the copycat problem. Slots 1.. hold the other agents valid at the present step within
  ``agent_radius`` of ego, nearest first (box-centre distance), ties by track id.
- Non-finite agent data is *masked, not raised*: a valid step whose state holds NaN/inf counts as
  unobserved (an agent whose present step is non-finite is not selected), and an agent whose box
  size is non-finite or not positive is dropped. A scene source that emits such values is then
  degraded, not fatal, which is what a planner in closed loop needs. Ego's present state defines
  the frame, so a non-finite one raises :class:`FeatureError` naming ``ego_history``.
- Map: lanes, lane connectors and crosswalks. Each lane centreline is cut into
  ``ceil(length / polyline_length)`` pieces of equal length (so no piece is longer than
  ``polyline_length`` and none is a sliver); each piece is sampled at Q evenly spaced stations.
  A crosswalk becomes its long axis (the line joining the mid-points of the short sides of its
  minimum-area rectangle, starting at the end nearer the outline's first vertex, so the direction
  does not depend on the world frame), cut the same way. Pieces whose nearest sample lies within
  ``map_radius`` of ego are kept, the P nearest first, ties by (object id, piece index).
  Distances are compared at 1 micrometre resolution so rounding never reorders ties.
- The segmentation of a map depends only on the map and on (polyline_length, Q); it is cached
  per :class:`RoadMap` object (maps are immutable) in a :class:`MapSegmentCache`.
- Targets: ego's future is its rear-axle pose, other agents' their box-centre pose. The topology
  labels are computed on box centres for everyone (ego's rear axle shifted to its box centre), so
  ``topo_agent`` and ``topo_map`` describe where the vehicles' bodies go.
"""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import shapely
from shapely.geometry import Polygon

from betop_planner.common.geometry import interpolate_polyline, rotate_vectors, to_local_points, to_local_poses
from betop_planner.common.state import AgentIndex, AgentType, EgoIndex, TrafficLightStatus
from betop_planner.common.vehicle import PACIFICA, VehicleParameters, rear_axle_to_center
from betop_planner.features.spec import (
    AGENT_FEATURES,
    MAP_POINT_FEATURES,
    TARGET_FEATURES,
    AgentCategory,
    FeatureSpec,
    PolylineType,
)
from betop_planner.maps.map_model import RoadMap
from betop_planner.scene import AgentTracks, ScenarioLog, Scene
from betop_planner.topology.agent_map import DEFAULT_DISTANCE_BOUND, DISTANCE_RESOLUTION, agent_map_labels
from betop_planner.topology.braids import DEFAULT_MIN_TRAVEL, DEFAULT_PROXIMITY, braid_labels

_CATEGORY_OF_TYPE = {
    int(AgentType.VEHICLE): int(AgentCategory.VEHICLE),
    int(AgentType.PEDESTRIAN): int(AgentCategory.PEDESTRIAN),
    int(AgentType.BICYCLE): int(AgentCategory.BICYCLE),
    int(AgentType.STATIC): int(AgentCategory.STATIC),
    int(AgentType.EGO): int(AgentCategory.EGO),
}


class FeatureError(ValueError):
    """Features cannot be built: the field named in the message is malformed."""


# ---------------------------------------------------------------------------------------------
# Map segmentation (cached per map)
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class MapSegments:
    """All polyline pieces of one map, in world coordinates.

    :param points: [S, Q, 2] sample points.
    :param headings: [S, Q] heading at each point.
    :param centre: [S, 2] centre of each piece's bounding circle (for a cheap radius pre-filter).
    :param radius: [S] radius of that circle.
    :param kind: [S] PolylineType.
    :param lane_index: [S] index into ``lane_ids`` (-1 for crosswalks).
    :param roadblock_index: [S] index into ``roadblock_ids`` (-1 for crosswalks).
    :param speed_limit: [S] [m/s], 0 where unknown.
    :param has_speed_limit: [S] bool.
    :param tie_rank: [S] rank of (object id, piece index): the tie-break among equal distances.
    :param lane_ids: lane ids of the map, in map order.
    :param roadblock_ids: roadblock ids of the map, in map order.
    """

    points: np.ndarray
    headings: np.ndarray
    centre: np.ndarray
    radius: np.ndarray
    kind: np.ndarray
    lane_index: np.ndarray
    roadblock_index: np.ndarray
    speed_limit: np.ndarray
    has_speed_limit: np.ndarray
    tie_rank: np.ndarray
    lane_ids: Tuple[str, ...]
    roadblock_ids: Tuple[str, ...]

    @property
    def num_segments(self) -> int:
        """:return: S."""
        return self.points.shape[0]


def _cut_polyline(polyline: np.ndarray, piece_length: float, num_points: int) -> np.ndarray:
    """Cut a polyline into equal pieces no longer than ``piece_length``, Q samples each.

    :param polyline: [N, 2] points.
    :param piece_length: [m] maximum piece length.
    :param num_points: Q.
    :return: [n, Q, 3] (x, y, heading) samples.
    """
    total = float(np.linalg.norm(np.diff(polyline, axis=0), axis=-1).sum())
    pieces = max(1, int(math.ceil(total / piece_length - 1e-9)))
    step = total / pieces
    frac = np.linspace(0.0, 1.0, num_points)  # [Q]
    stations = (np.arange(pieces)[:, None] + frac[None, :]) * step  # [n, Q]
    return interpolate_polyline(polyline, stations)


def crosswalk_axis(outline: np.ndarray) -> np.ndarray:
    """The long axis of a crosswalk outline.

    :param outline: [N, 2] polygon vertices.
    :return: [2, 2] axis end points, the first nearer the outline's first vertex.
    """
    outline = np.asarray(outline, dtype=np.float64)
    rect = shapely.oriented_envelope(Polygon(outline)) if len(outline) >= 3 else None
    if rect is not None and rect.geom_type == "Polygon" and rect.area > 0:
        c = np.asarray(rect.exterior.coords)[:4]  # [4, 2]
        e0 = np.linalg.norm(c[1] - c[0])
        e1 = np.linalg.norm(c[2] - c[1])
        if e0 <= e1:  # sides (0,1) and (2,3) are the short ones
            ends = np.stack([(c[0] + c[1]) / 2.0, (c[2] + c[3]) / 2.0])
        else:
            ends = np.stack([(c[1] + c[2]) / 2.0, (c[3] + c[0]) / 2.0])
    else:  # degenerate outline: its two farthest vertices
        d = np.linalg.norm(outline[:, None] - outline[None], axis=-1)
        i, j = np.unravel_index(np.argmax(d), d.shape)
        ends = outline[[i, j]]
    if np.linalg.norm(ends[1] - outline[0]) < np.linalg.norm(ends[0] - outline[0]):
        ends = ends[::-1]
    return ends


def segment_map(road_map: RoadMap, polyline_length: float, num_points: int) -> MapSegments:
    """Cut every lane, lane connector and crosswalk of a map into feature polylines.

    :param road_map: the map.
    :param polyline_length: [m] maximum piece length.
    :param num_points: Q samples per piece.
    :return: the map's pieces.
    """
    if not polyline_length > 0:
        raise FeatureError(f"polyline_length must be positive, got {polyline_length}")
    if num_points < 2:
        raise FeatureError(f"points_per_polyline must be >= 2, got {num_points}")
    lane_ids = tuple(road_map.lanes)
    roadblock_ids = tuple(road_map.roadblocks)
    rb_index = {rb: i for i, rb in enumerate(roadblock_ids)}
    samples: List[np.ndarray] = []
    kind: List[int] = []
    lane_index: List[int] = []
    roadblock_index: List[int] = []
    speed: List[float] = []
    keys: List[Tuple[str, int, int]] = []
    for li, lane_id in enumerate(lane_ids):
        lane = road_map.lanes[lane_id]
        cut = _cut_polyline(lane.centerline, polyline_length, num_points)
        t = int(PolylineType.LANE_CONNECTOR if lane.is_connector else PolylineType.LANE)
        samples.append(cut)
        n = len(cut)
        kind += [t] * n
        lane_index += [li] * n
        roadblock_index += [rb_index[lane.roadblock_id]] * n
        speed += [np.nan if lane.speed_limit is None else float(lane.speed_limit)] * n
        keys += [(lane_id, t, k) for k in range(n)]
    for cw_id, cw in road_map.crosswalks.items():
        cut = _cut_polyline(crosswalk_axis(cw.polygon), polyline_length, num_points)
        samples.append(cut)
        n = len(cut)
        kind += [int(PolylineType.CROSSWALK)] * n
        lane_index += [-1] * n
        roadblock_index += [-1] * n
        speed += [np.nan] * n
        keys += [(cw_id, int(PolylineType.CROSSWALK), k) for k in range(n)]
    if samples:
        cut_all = np.concatenate(samples)  # [S, Q, 3]
    else:
        cut_all = np.zeros((0, num_points, 3))
    points = cut_all[..., :2]
    lo, hi = points.min(1, initial=np.inf), points.max(1, initial=-np.inf)
    centre = (lo + hi) / 2.0 if len(points) else np.zeros((0, 2))
    radius = np.linalg.norm(points - centre[:, None], axis=-1).max(-1, initial=0.0)
    speed_arr = np.asarray(speed, dtype=np.float64).reshape(-1)
    rank = np.empty(len(keys), dtype=np.int64)
    rank[sorted(range(len(keys)), key=keys.__getitem__)] = np.arange(len(keys))
    return MapSegments(
        points=points,
        headings=cut_all[..., 2],
        centre=centre,
        radius=radius,
        kind=np.asarray(kind, dtype=np.int64).reshape(-1),
        lane_index=np.asarray(lane_index, dtype=np.int64).reshape(-1),
        roadblock_index=np.asarray(roadblock_index, dtype=np.int64).reshape(-1),
        speed_limit=np.nan_to_num(speed_arr, nan=0.0),
        has_speed_limit=np.isfinite(speed_arr),
        tie_rank=rank,
        lane_ids=lane_ids,
        roadblock_ids=roadblock_ids,
    )


class MapSegmentCache:
    """Segmentations of maps, held while the map object lives (maps are immutable).

    :param max_maps: segmentations kept per cache beyond which the oldest is dropped.
    """

    def __init__(self, max_maps: int = 16) -> None:
        self._max_maps = max_maps
        self._store: "weakref.WeakKeyDictionary[RoadMap, Dict[Tuple[float, int], MapSegments]]" = weakref.WeakKeyDictionary()

    def get(self, road_map: RoadMap, polyline_length: float, num_points: int) -> MapSegments:
        """:param road_map: map. :param polyline_length: [m]. :param num_points: Q. :return: its (cached) segmentation."""
        per_map = self._store.get(road_map)
        if per_map is None:
            if len(self._store) >= self._max_maps:
                oldest = next(iter(self._store.keys()), None)
                if oldest is not None:
                    del self._store[oldest]
            per_map = {}
            self._store[road_map] = per_map
        key = (float(polyline_length), int(num_points))
        if key not in per_map:
            per_map[key] = segment_map(road_map, polyline_length, num_points)
        return per_map[key]

    def __len__(self) -> int:
        """:return: number of maps held."""
        return len(self._store)


DEFAULT_SEGMENT_CACHE = MapSegmentCache()


# ---------------------------------------------------------------------------------------------
# Selection helpers
# ---------------------------------------------------------------------------------------------


def _quantised(distance: np.ndarray) -> np.ndarray:
    return np.rint(distance / DISTANCE_RESOLUTION).astype(np.int64)


def _ego_origin(scene: Scene) -> np.ndarray:
    ego = scene.ego_state
    if not np.isfinite(ego[[EgoIndex.X, EgoIndex.Y, EgoIndex.HEADING, EgoIndex.VX, EgoIndex.VY]]).all():
        raise FeatureError(f"scene '{scene.scenario_id}': ego_history present state holds non-finite values {ego}")
    return ego[[EgoIndex.X, EgoIndex.Y, EgoIndex.HEADING]].astype(np.float64)


def _usable_steps(tracks: AgentTracks) -> np.ndarray:
    """:return: [N, T] valid steps with finite states, of agents with a finite positive size."""
    finite = np.isfinite(tracks.states).all(-1)  # [N, T]
    size_ok = np.isfinite(tracks.sizes).all(-1) & (tracks.sizes > 0).all(-1)  # [N]
    return tracks.valid & finite & size_ok[:, None]


def select_agents(scene: Scene, spec: FeatureSpec, origin: Optional[np.ndarray] = None) -> np.ndarray:
    """Track indices of the agents that fill slots 1.. (nearest first, ties by track id).

    :param scene: the scene.
    :param spec: sizes.
    :param origin: [3] ego pose (computed when omitted).
    :return: [K <= A-1] indices into ``scene.agents``.
    """
    origin = _ego_origin(scene) if origin is None else origin
    tracks = scene.agents
    if tracks.num_agents == 0 or spec.num_agents <= 1:
        return np.zeros(0, dtype=np.int64)
    usable = _usable_steps(tracks)[:, -1]  # present step
    xy = np.where(usable[:, None], tracks.states[:, -1, :2], 0.0)
    dist = np.linalg.norm(xy - origin[:2], axis=-1)
    cand = np.nonzero(usable & (dist <= spec.agent_radius))[0]
    dq = _quantised(dist[cand])
    ids = [str(tracks.ids[i]) for i in cand]
    order = sorted(range(len(cand)), key=lambda k: (dq[k], ids[k]))
    return cand[order][: spec.num_agents - 1].astype(np.int64)


def _time_window(num_steps: int, wanted: int) -> Tuple[int, int]:
    """:return: (first source step, first destination slot) aligning the last steps to the window end."""
    if num_steps >= wanted:
        return num_steps - wanted, 0
    return 0, wanted - num_steps


# ---------------------------------------------------------------------------------------------
# Features
# ---------------------------------------------------------------------------------------------


def _agent_features(scene: Scene, spec: FeatureSpec, origin: np.ndarray, vehicle: VehicleParameters) -> Dict[str, np.ndarray]:
    a, h = spec.num_agents, spec.num_history
    history = np.zeros((a, h, AGENT_FEATURES), dtype=np.float32)
    history_mask = np.zeros((a, h), dtype=bool)
    agent_type = np.zeros(a, dtype=np.int64)
    agent_mask = np.zeros(a, dtype=bool)

    ego = scene.ego_state
    history[0, h - 1] = [0.0, 0.0, 1.0, 0.0, ego[EgoIndex.VX], ego[EgoIndex.VY], vehicle.length, vehicle.width]
    history_mask[0, h - 1] = True
    agent_type[0] = int(AgentCategory.EGO)
    agent_mask[0] = True

    sel = select_agents(scene, spec, origin)
    k = len(sel)
    if k:
        tracks = scene.agents
        src, dst = _time_window(tracks.num_steps, h)
        states = tracks.states[sel, src:]  # [K, H', 5]
        usable = _usable_steps(tracks)[sel, src:]  # [K, H']
        states = np.where(usable[..., None], states, 0.0)
        xy = to_local_points(states[..., :2], origin)  # [K, H', 2]
        rel_heading = states[..., AgentIndex.HEADING] - origin[2]
        vel = rotate_vectors(states[..., [AgentIndex.VX, AgentIndex.VY]], -origin[2])
        size = np.broadcast_to(tracks.sizes[sel][:, None, :], states.shape[:2] + (2,))
        feat = np.concatenate([xy, np.cos(rel_heading)[..., None], np.sin(rel_heading)[..., None], vel, size], -1)  # [K, H', 8]
        history[1 : 1 + k, dst:] = np.where(usable[..., None], feat, 0.0)
        history_mask[1 : 1 + k, dst:] = usable
        agent_type[1 : 1 + k] = [_CATEGORY_OF_TYPE[int(t)] for t in tracks.types[sel]]
        agent_mask[1 : 1 + k] = True
    return {
        "agent_history": history,
        "agent_history_mask": history_mask,
        "agent_type": agent_type,
        "agent_mask": agent_mask,
    }


def _map_features(scene: Scene, spec: FeatureSpec, origin: np.ndarray, cache: MapSegmentCache) -> Dict[str, np.ndarray]:
    p, q = spec.num_polylines, spec.points_per_polyline
    out = {
        "map_points": np.zeros((p, q, MAP_POINT_FEATURES), dtype=np.float32),
        "map_points_mask": np.zeros((p, q), dtype=bool),
        "map_mask": np.zeros(p, dtype=bool),
        "map_type": np.zeros(p, dtype=np.int64),
        "map_on_route": np.zeros(p, dtype=bool),
        "map_traffic_light": np.full(p, int(TrafficLightStatus.UNKNOWN), dtype=np.int64),
        "map_speed_limit": np.zeros(p, dtype=np.float32),
        "map_has_speed_limit": np.zeros(p, dtype=bool),
    }
    seg = cache.get(scene.map, spec.polyline_length, q)
    if seg.num_segments == 0 or p == 0:
        return out
    # cheap pre-filter by bounding circle, then the exact nearest-sample distance
    reach = np.linalg.norm(seg.centre - origin[:2], axis=-1) - seg.radius
    cand = np.nonzero(reach <= spec.map_radius + 1e-6)[0]
    if len(cand) == 0:
        return out
    local = to_local_points(seg.points[cand], origin)  # [C, Q, 2]
    nearest = np.sqrt((local * local).sum(-1).min(-1))  # [C]
    inside = nearest <= spec.map_radius
    cand, local, nearest = cand[inside], local[inside], nearest[inside]
    order = np.lexsort((seg.tie_rank[cand], _quantised(nearest)))[:p]
    chosen = cand[order]  # [P'] segment indices, nearest first
    n = len(chosen)

    rel_heading = seg.headings[chosen] - origin[2]  # [P', Q]
    out["map_points"][:n] = np.concatenate([local[order], np.cos(rel_heading)[..., None], np.sin(rel_heading)[..., None]], -1)
    out["map_points_mask"][:n] = True
    out["map_mask"][:n] = True
    out["map_type"][:n] = seg.kind[chosen]

    rb_index = {rb: i for i, rb in enumerate(seg.roadblock_ids)} if scene.route_roadblock_ids else {}
    route = np.zeros(len(seg.roadblock_ids) + 1, dtype=bool)  # last entry: "no roadblock" (crosswalks)
    for rb in scene.route_roadblock_ids:
        if rb in rb_index:
            route[rb_index[rb]] = True
    out["map_on_route"][:n] = route[seg.roadblock_index[chosen]]

    lights = np.full(len(seg.lane_ids) + 1, int(TrafficLightStatus.UNKNOWN), dtype=np.int64)
    if scene.traffic_lights:
        lane_index = {lid: i for i, lid in enumerate(seg.lane_ids)}
        for lane_id, status in scene.traffic_lights.items():
            if lane_id in lane_index:
                lights[lane_index[lane_id]] = int(status)
    out["map_traffic_light"][:n] = lights[seg.lane_index[chosen]]
    out["map_speed_limit"][:n] = seg.speed_limit[chosen]
    out["map_has_speed_limit"][:n] = seg.has_speed_limit[chosen]
    return out


def build_features(
    scene: Scene,
    spec: FeatureSpec = FeatureSpec(),
    vehicle: VehicleParameters = PACIFICA,
    segment_cache: Optional[MapSegmentCache] = None,
) -> Dict[str, np.ndarray]:
    """Model inputs of one scene (keys and shapes of :mod:`betop_planner.features.spec`).

    :param scene: the planner's view at one iteration.
    :param spec: sizes.
    :param vehicle: ego geometry (its length and width fill ego's slot).
    :param segment_cache: map segmentation cache (the module's default when omitted).
    :return: inputs plus ``ego_pose``.
    """
    if spec.num_agents < 1 or spec.num_history < 1:
        raise FeatureError(f"spec needs num_agents >= 1 and num_history >= 1, got {spec}")
    origin = _ego_origin(scene)
    cache = DEFAULT_SEGMENT_CACHE if segment_cache is None else segment_cache
    features = _agent_features(scene, spec, origin, vehicle)
    features.update(_map_features(scene, spec, origin, cache))
    features["ego_pose"] = origin.copy()
    return features


# ---------------------------------------------------------------------------------------------
# Targets and labels
# ---------------------------------------------------------------------------------------------


def build_targets(
    scene: Scene,
    future_ego: np.ndarray,
    future_agents: AgentTracks,
    features: Dict[str, np.ndarray],
    spec: FeatureSpec = FeatureSpec(),
    vehicle: VehicleParameters = PACIFICA,
    proximity: float = DEFAULT_PROXIMITY,
    min_travel: float = DEFAULT_MIN_TRAVEL,
    map_distance_bound: float = DEFAULT_DISTANCE_BOUND,
) -> Dict[str, np.ndarray]:
    """Training targets and BeTop labels for the features of a scene.

    :param scene: the scene the features were built from.
    :param future_ego: [F', EgoIndex.SIZE] ego states after the present (rear axle); fewer than F
        rows leave the tail masked, non-finite rows are masked.
    :param future_agents: tracks after the present, matched to the selected agents by track id.
    :param features: the output of :func:`build_features` for this scene.
    :param spec: sizes.
    :param vehicle: ego geometry (rear axle -> box centre for the labels).
    :param proximity: [m] braid pair-distance bound.
    :param min_travel: [m] braid minimum travel.
    :param map_distance_bound: [m] agent-map bound.
    :return: agent_future, agent_future_mask, topo_agent, topo_map.
    """
    a, f = spec.num_agents, spec.num_future
    origin = np.asarray(features["ego_pose"], dtype=np.float64)
    sel = select_agents(scene, spec, origin)
    if int(features["agent_mask"].sum()) != 1 + len(sel):
        raise FeatureError(
            f"features.agent_mask holds {int(features['agent_mask'].sum())} agents but scene "
            f"'{scene.scenario_id}' selects {1 + len(sel)}: features were built from another scene or spec"
        )
    if len(sel):
        present_xy = to_local_points(scene.agents.states[sel, -1, :2], origin)  # [K, 2]
        if not np.allclose(present_xy, features["agent_history"][1 : 1 + len(sel), -1, :2], atol=1e-3):
            raise FeatureError(
                f"features.agent_history does not match the agents of scene '{scene.scenario_id}': features were built from another scene or spec"
            )
    future_ego = np.asarray(future_ego, dtype=np.float64)
    if future_ego.ndim != 2 or future_ego.shape[1] != EgoIndex.SIZE:
        raise FeatureError(f"future_ego must be [F, {int(EgoIndex.SIZE)}], got {future_ego.shape}")

    poses = np.zeros((a, f, TARGET_FEATURES), dtype=np.float64)
    mask = np.zeros((a, f), dtype=bool)
    ego_rows = future_ego[:f, :3]
    ego_ok = np.isfinite(ego_rows).all(-1)
    poses[0, : len(ego_rows)] = np.where(ego_ok[:, None], to_local_poses(np.where(ego_ok[:, None], ego_rows, 0.0), origin), 0.0)
    mask[0, : len(ego_rows)] = ego_ok

    if len(sel) and future_agents.num_agents:
        index_of = {str(tid): i for i, tid in enumerate(future_agents.ids)}
        rows = np.array([index_of.get(str(scene.agents.ids[i]), -1) for i in sel], dtype=np.int64)
        found = rows >= 0
        if found.any():
            slots = 1 + np.nonzero(found)[0]
            src = future_agents.states[rows[found], :f, :3]  # [K, F', 3]
            ok = _usable_steps(future_agents)[rows[found], :f]
            local = to_local_poses(np.where(ok[..., None], src, 0.0), origin)
            poses[slots, : src.shape[1]] = np.where(ok[..., None], local, 0.0)
            mask[slots, : src.shape[1]] = ok

    # labels on box centres: ego's rear axle moved to its centre; others already are centres
    centres = poses.copy()
    centres[0] = np.where(mask[0, :, None], rear_axle_to_center(poses[0], vehicle), 0.0)
    last = features["agent_history"][:, -1]  # [A, 8] present step (ego's is its rear axle)
    present = np.stack([last[:, 0], last[:, 1], np.arctan2(last[:, 3], last[:, 2])], -1).astype(np.float64)
    present[0] = rear_axle_to_center(np.zeros(3), vehicle)
    present_ok = features["agent_history_mask"][:, -1]
    label_mask = mask & present_ok[:, None]
    topo_agent = braid_labels(centres[None, ..., :2], label_mask[None], present[None], proximity=proximity, min_travel=min_travel)[0]
    map_mask = features["map_points_mask"] & features["map_mask"][:, None]
    topo_map = agent_map_labels(
        centres[None, ..., :2],
        label_mask[None],
        features["map_points"][None, ..., :2].astype(np.float64),
        map_mask[None],
        distance_bound=map_distance_bound,
    )[0]
    return {
        "agent_future": poses.astype(np.float32),
        "agent_future_mask": mask,
        "topo_agent": topo_agent.astype(np.float32),
        "topo_map": topo_map.astype(np.float32),
    }


def build_sample(log: ScenarioLog, iteration: int, spec: FeatureSpec = FeatureSpec()) -> Dict[str, np.ndarray]:
    """Features and targets of one training sample.

    :param log: the scenario log.
    :param iteration: scenario iteration (the present step).
    :param spec: sizes.
    :return: the union of :func:`build_features` and :func:`build_targets`.
    """
    scene = log.scene_at(iteration)
    features = build_features(scene, spec)
    targets = build_targets(scene, log.future_ego(iteration, spec.num_future), log.future_agents(iteration, spec.num_future), features, spec)
    features.update(targets)
    return features


__all__: Sequence[str] = (
    "DEFAULT_SEGMENT_CACHE",
    "FeatureError",
    "MapSegmentCache",
    "MapSegments",
    "build_features",
    "build_sample",
    "build_targets",
    "crosswalk_axis",
    "segment_map",
    "select_agents",
)
