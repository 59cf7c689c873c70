"""Procedural road maps for the synthetic scenarios: straight roads, 4-way / T intersections and
an on-ramp merge, built from lanes whose boundaries are offsets of their centrelines.

Adjacent lanes share their boundary polylines exactly (they are offsets of the same reference
line) and every successor starts at its predecessor's end point, so the drivable area is one
connected region. Ids follow fixed patterns (see the ``*_id`` helpers) so that scenario builders
can name lanes without searching.

Traffic drives on the right. Headings are in the world frame, x east, y north.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from betop_planner.common.geometry import offset_polyline, resample_polyline
from betop_planner.maps.map_model import Crosswalk, Lane, MapError, Roadblock, RoadMap, StopLine

LANE_WIDTH = 3.5  # [m]
URBAN_SPEED_LIMIT = 13.4  # [m/s] 30 mph
ARTERIAL_SPEED_LIMIT = 15.6  # [m/s] 35 mph
POINT_SPACING = 1.0  # [m] centreline sampling
SHOULDER_WIDTH = 1.0  # [m] drivable strip beside every kerb-side lane
CROSSWALK_DEPTH = 4.0  # [m] extent of a crosswalk along the road
STOP_LINE_DEPTH = 0.5  # [m]
INTERSECTION_MARGIN = 8.0  # [m] room between the crossing road's edge and the stop line (sets turn radii: right ~9.75 m)
MOVEMENTS = ("straight", "left", "right")


# ------------------------------------------------------------------------------------- helpers
def _line(start: Sequence[float], end: Sequence[float]) -> np.ndarray:
    """:param start: (x, y). :param end: (x, y). :return: [P, 2] straight polyline sampled at POINT_SPACING."""
    pts = np.array([start, end], dtype=np.float64)
    return resample_polyline(pts, spacing=POINT_SPACING)


def bezier_curve(start: np.ndarray, start_heading: float, end: np.ndarray, end_heading: float, tangent: float) -> np.ndarray:
    """Cubic Bezier between two poses, resampled at POINT_SPACING.

    :param start: (x, y) first point.
    :param start_heading: [rad] heading at the first point.
    :param end: (x, y) last point.
    :param end_heading: [rad] heading at the last point.
    :param tangent: [m] distance of the inner control points from the ends.
    :return: [P, 2] polyline.
    """
    p0, p3 = np.asarray(start, dtype=np.float64), np.asarray(end, dtype=np.float64)
    p1 = p0 + tangent * np.array([np.cos(start_heading), np.sin(start_heading)])
    p2 = p3 - tangent * np.array([np.cos(end_heading), np.sin(end_heading)])
    t = np.linspace(0.0, 1.0, 400)[:, None]
    dense = (1 - t) ** 3 * p0 + 3 * (1 - t) ** 2 * t * p1 + 3 * (1 - t) * t**2 * p2 + t**3 * p3
    out = resample_polyline(dense, spacing=POINT_SPACING)
    out[0], out[-1] = p0, p3  # exact end points keep successors geometrically attached
    return out


def _lane(
    lane_id: str,
    roadblock_id: str,
    centerline: np.ndarray,
    width: float,
    speed_limit: float,
    is_connector: bool = False,
    has_traffic_light: bool = False,
) -> Lane:
    """:return: a lane whose boundaries are the centreline offset by half the width (no links yet)."""
    return Lane(
        id=lane_id,
        roadblock_id=roadblock_id,
        centerline=centerline,
        left_boundary=offset_polyline(centerline, width / 2.0),
        right_boundary=offset_polyline(centerline, -width / 2.0),
        speed_limit=speed_limit,
        is_connector=is_connector,
        has_traffic_light=has_traffic_light,
    )


class _Builder:
    """Collects lanes and roadblocks, then links them (successors, predecessors, neighbours)."""

    def __init__(self) -> None:
        self.lanes: Dict[str, Lane] = {}
        self.succ: Dict[str, List[str]] = {}
        self.rb_lanes: Dict[str, List[str]] = {}
        self.rb_connector: Dict[str, bool] = {}
        self.neighbours: Dict[str, Tuple[Optional[str], Optional[str]]] = {}
        self.crosswalks: List[Crosswalk] = []
        self.stop_lines: List[StopLine] = []
        self.drivable_areas: List[np.ndarray] = []

    def add(self, lane: Lane) -> None:
        self.lanes[lane.id] = lane
        self.succ.setdefault(lane.id, [])
        self.rb_lanes.setdefault(lane.roadblock_id, []).append(lane.id)
        self.rb_connector[lane.roadblock_id] = lane.is_connector

    def link(self, a: str, b: str) -> None:
        end, start = self.lanes[a].centerline[-1], self.lanes[b].centerline[0]
        if np.linalg.norm(end - start) > 1e-6:
            raise MapError(f"lane '{b}' does not start where its predecessor '{a}' ends")
        self.succ[a].append(b)

    def set_neighbours(self, ordered_left_to_right: Sequence[str]) -> None:
        for k, lid in enumerate(ordered_left_to_right):
            left = ordered_left_to_right[k - 1] if k > 0 else None
            right = ordered_left_to_right[k + 1] if k + 1 < len(ordered_left_to_right) else None
            self.neighbours[lid] = (left, right)

    def build(self, name: str) -> RoadMap:
        pred: Dict[str, List[str]] = {lid: [] for lid in self.lanes}
        for a, bs in self.succ.items():
            for b in bs:
                pred[b].append(a)
        lanes = []
        for lid, ln in self.lanes.items():
            left, right = self.neighbours.get(lid, (None, None))
            lanes.append(
                Lane(
                    id=ln.id,
                    roadblock_id=ln.roadblock_id,
                    centerline=ln.centerline,
                    left_boundary=ln.left_boundary,
                    right_boundary=ln.right_boundary,
                    speed_limit=ln.speed_limit,
                    predecessors=tuple(pred[lid]),
                    successors=tuple(self.succ[lid]),
                    is_connector=ln.is_connector,
                    left_neighbor=left,
                    right_neighbor=right,
                    has_traffic_light=ln.has_traffic_light,
                )
            )
        rb_succ: Dict[str, List[str]] = {rb: [] for rb in self.rb_lanes}
        rb_pred: Dict[str, List[str]] = {rb: [] for rb in self.rb_lanes}
        for a, bs in self.succ.items():
            for b in bs:
                ra, rb = self.lanes[a].roadblock_id, self.lanes[b].roadblock_id
                if rb not in rb_succ[ra]:
                    rb_succ[ra].append(rb)
                if ra not in rb_pred[rb]:
                    rb_pred[rb].append(ra)
        roadblocks = [Roadblock(rb, tuple(ids), self.rb_connector[rb], tuple(rb_pred[rb]), tuple(rb_succ[rb])) for rb, ids in self.rb_lanes.items()]
        # A shoulder beside the kerb-side lane: nuPlan's roadblock polygons reach the kerb, past the
        # outer lane boundary, and a tracked car that widens a turn a little is still on the road.
        shoulders = [
            np.concatenate([ln.right_boundary, offset_polyline(ln.right_boundary, -SHOULDER_WIDTH)[::-1]])
            for ln in lanes
            if not ln.is_connector and ln.right_neighbor is None
        ]
        return RoadMap(name, lanes, roadblocks, self.crosswalks, self.stop_lines, self.drivable_areas + shoulders)


def _rect(center: np.ndarray, heading: float, length: float, width: float) -> np.ndarray:
    """:return: [4, 2] rectangle corners (length along heading)."""
    c, s = np.cos(heading), np.sin(heading)
    u, v = np.array([c, s]) * length / 2.0, np.array([-s, c]) * width / 2.0
    return np.stack([center + u + v, center - u + v, center - u - v, center + u - v])


# ------------------------------------------------------------------------------------- straight road
def road_lane_id(direction: str, segment: int, index: int) -> str:
    """:param direction: 'fwd' (+x) or 'bwd' (-x). :param segment: segment in driving order.
    :param index: 0 = next to the centre line. :return: lane id."""
    return f"{direction}_{segment}_{index}"


def road_roadblock_id(direction: str, segment: int) -> str:
    """:param direction: 'fwd' or 'bwd'. :param segment: segment in driving order. :return: roadblock id."""
    return f"{direction}_{segment}"


@dataclass(frozen=True)
class StraightRoadConfig:
    """A straight two-way road along +x from x = 0 to x = length.

    :param length: [m] road length.
    :param num_forward: lanes driving +x (below y = 0).
    :param num_backward: lanes driving -x (above y = 0).
    :param num_segments: roadblocks per direction (routes then hold several roadblocks).
    :param lane_width: [m].
    :param speed_limit: [m/s].
    :param drop_forward_lane_at_segment: forward segments from this one on lose the rightmost lane.
    :param crosswalk_x: x of a mid-block crosswalk, or None.
    """

    length: float = 480.0
    num_forward: int = 1
    num_backward: int = 1
    num_segments: int = 4
    lane_width: float = LANE_WIDTH
    speed_limit: float = URBAN_SPEED_LIMIT
    drop_forward_lane_at_segment: Optional[int] = None
    crosswalk_x: Optional[float] = None

    def __post_init__(self) -> None:
        if self.num_forward < 1 or self.num_backward < 0 or self.num_segments < 1:
            raise MapError(f"straight road needs num_forward >= 1, num_backward >= 0, num_segments >= 1, got {self}")
        if self.drop_forward_lane_at_segment is not None and not (
            self.num_forward >= 2 and 0 < self.drop_forward_lane_at_segment < self.num_segments
        ):
            raise MapError("drop_forward_lane_at_segment needs >= 2 forward lanes and an inner segment index")


@lru_cache(maxsize=32)  # maps are immutable: scenarios with the same layout share one
def straight_road(config: StraightRoadConfig, name: str = "straight_road") -> RoadMap:
    """Build a straight two-way road.

    :param config: road layout.
    :param name: map name.
    :return: the map; forward lane ``fwd_k_i`` lies at y = -(i + 0.5) * lane_width.
    """
    b = _Builder()
    w, n_seg = config.lane_width, config.num_segments
    seg_len = config.length / n_seg
    for direction, count, sign in (("fwd", config.num_forward, -1.0), ("bwd", config.num_backward, 1.0)):
        for k in range(n_seg):
            n_here = count
            if direction == "fwd" and config.drop_forward_lane_at_segment is not None and k >= config.drop_forward_lane_at_segment:
                n_here = count - 1
            ids = []
            for i in range(n_here):
                y = sign * (i + 0.5) * w
                x0, x1 = (
                    (k * seg_len, (k + 1) * seg_len)
                    if direction == "fwd"
                    else (
                        config.length - k * seg_len,
                        config.length - (k + 1) * seg_len,
                    )
                )
                lid = road_lane_id(direction, k, i)
                b.add(_lane(lid, road_roadblock_id(direction, k), _line((x0, y), (x1, y)), w, config.speed_limit))
                ids.append(lid)
                if k > 0 and road_lane_id(direction, k - 1, i) in b.lanes:
                    b.link(road_lane_id(direction, k - 1, i), lid)
            b.set_neighbours(ids)
    if config.crosswalk_x is not None:
        half_fwd, half_bwd = config.num_forward * w, config.num_backward * w
        center = np.array([config.crosswalk_x, (half_bwd - half_fwd) / 2.0])
        b.crosswalks.append(Crosswalk("crosswalk_0", _rect(center, np.pi / 2, half_fwd + half_bwd, CROSSWALK_DEPTH)))
    return b.build(name)


# ------------------------------------------------------------------------------------- intersection
def inbound_lane_id(arm: int, index: int) -> str:
    """:param arm: approach arm. :param index: lane, 0 = next to the centre line. :return: id of a lane driving towards the centre."""
    return f"in_{arm}_{index}"


def outbound_lane_id(arm: int, index: int) -> str:
    """:param arm: arm. :param index: lane, 0 = next to the centre line. :return: id of a lane driving away from the centre."""
    return f"out_{arm}_{index}"


def connector_lane_id(arm: int, movement: str, index: int) -> str:
    """:param arm: approach arm. :param movement: 'straight', 'left' or 'right'. :param index: inbound lane. :return: connector id."""
    return f"conn_{arm}_{movement}_{index}"


def connector_roadblock_id(arm: int, movement: str) -> str:
    """:param arm: approach arm. :param movement: movement. :return: roadblock connector id."""
    return f"junction_{arm}_{movement}"


def movement_exit_arm(arm: int, movement: str) -> int:
    """Arm ``k`` carries traffic heading ``k * 90`` deg towards the centre (arm 0 drives east from the west).

    :param arm: approach arm.
    :param movement: 'straight', 'left' or 'right'.
    :return: the arm it leaves by.
    """
    if movement not in MOVEMENTS:
        raise MapError(f"unknown movement '{movement}'; choose one of {MOVEMENTS}")
    return (arm + {"straight": 2, "left": -1, "right": 1}[movement]) % 4


@dataclass(frozen=True)
class IntersectionConfig:
    """A 4-way (or T, with an arm left out) intersection centred at the origin.

    :param arms: arms present (0: west, 1: south, 2: east, 3: north, by where traffic comes from).
    :param lanes_per_direction: lanes per arm and direction.
    :param arm_length: [m] length of each arm's lanes.
    :param lane_width: [m].
    :param speed_limit: [m/s].
    :param traffic_lights: connectors are signalised.
    :param stop_signs: arms whose stop lines are stop signs (ignored when signalised).
    :param crosswalks: a crosswalk across every arm, just inside the stop lines.
    """

    arms: Tuple[int, ...] = (0, 1, 2, 3)
    lanes_per_direction: int = 1
    arm_length: float = 300.0
    lane_width: float = LANE_WIDTH
    speed_limit: float = URBAN_SPEED_LIMIT
    traffic_lights: bool = False
    stop_signs: Tuple[int, ...] = ()
    crosswalks: bool = False

    def __post_init__(self) -> None:
        if len(set(self.arms)) < 3 or not set(self.arms) <= {0, 1, 2, 3}:
            raise MapError(f"an intersection needs at least 3 distinct arms out of 0..3, got {self.arms}")
        if self.lanes_per_direction < 1:
            raise MapError(f"lanes_per_direction must be >= 1, got {self.lanes_per_direction}")

    @property
    def stop_distance(self) -> float:
        """:return: [m] distance from the centre to the stop lines (where connectors start)."""
        return self.lanes_per_direction * self.lane_width + INTERSECTION_MARGIN


def _rotate(points: np.ndarray, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.stack([c * points[..., 0] - s * points[..., 1], s * points[..., 0] + c * points[..., 1]], -1)


@lru_cache(maxsize=32)  # maps are immutable: scenarios with the same layout share one
def intersection(config: IntersectionConfig, name: str = "intersection") -> RoadMap:
    """Build an intersection with straight, left and right connectors from every approach.

    Left turns leave from the innermost lane, right turns from the outermost, straight from all.

    :param config: layout.
    :param name: map name.
    :return: the map.
    """
    b = _Builder()
    n, w, d, length = config.lanes_per_direction, config.lane_width, config.stop_distance, config.arm_length
    arms = sorted(set(config.arms))
    for a in arms:
        theta = a * np.pi / 2.0
        in_ids, out_ids = [], []
        for i in range(n):
            y = (i + 0.5) * w
            cin = _rotate(_line((-(d + length), -y), (-d, -y)), theta)
            cout = _rotate(_line((-d, y), (-(d + length), y)), theta)
            b.add(_lane(inbound_lane_id(a, i), f"in_{a}", cin, w, config.speed_limit))
            b.add(_lane(outbound_lane_id(a, i), f"out_{a}", cout, w, config.speed_limit))
            in_ids.append(inbound_lane_id(a, i))
            out_ids.append(outbound_lane_id(a, i))
        b.set_neighbours(in_ids)
        b.set_neighbours(out_ids)
    for a in arms:
        for mv in MOVEMENTS:
            exit_arm = movement_exit_arm(a, mv)
            if exit_arm not in arms:
                continue
            pairs = {"straight": [(i, i) for i in range(n)], "left": [(0, 0)], "right": [(n - 1, n - 1)]}[mv]
            for i, j in pairs:
                src, dst = b.lanes[inbound_lane_id(a, i)], b.lanes[outbound_lane_id(exit_arm, j)]
                p0, p3 = src.centerline[-1], dst.centerline[0]
                h0, h3 = a * np.pi / 2.0, exit_arm * np.pi / 2.0 + np.pi
                chord = float(np.linalg.norm(p3 - p0))
                tangent = chord / 3.0 if mv == "straight" else 0.5523 * chord / np.sqrt(2.0)
                cid = connector_lane_id(a, mv, i)
                b.add(
                    _lane(
                        cid,
                        connector_roadblock_id(a, mv),
                        bezier_curve(p0, h0, p3, h3, tangent),
                        w,
                        config.speed_limit,
                        is_connector=True,
                        has_traffic_light=config.traffic_lights,
                    )
                )
                b.link(src.id, cid)
                b.link(cid, dst.id)
                kind = "traffic_light" if config.traffic_lights else ("stop_sign" if a in config.stop_signs else None)
                if kind is not None:
                    line_center = p0 - STOP_LINE_DEPTH / 2.0 * np.array([np.cos(h0), np.sin(h0)])
                    b.stop_lines.append(StopLine(f"stop_{cid}", _rect(line_center, h0, STOP_LINE_DEPTH, w), cid, kind))
    # The junction box is drivable as a whole, as nuPlan's intersection / roadblock-connector
    # polygons are: a turning car whose tracker cuts or widens the curve is still on the road.
    # On the side of a missing arm the box stops at the through road's edge.
    half = {a: (d if a in arms else n * w) for a in range(4)}
    b.drivable_areas.append(np.array([[-half[0], -half[1]], [half[2], -half[1]], [half[2], half[3]], [-half[0], half[3]]]))
    if config.crosswalks:
        road = 2 * n * w
        for a in arms:
            center = _rotate(np.array([-(n * w + 0.5 + CROSSWALK_DEPTH / 2.0), 0.0]), a * np.pi / 2.0)
            b.crosswalks.append(Crosswalk(f"crosswalk_{a}", _rect(center, a * np.pi / 2.0 + np.pi / 2.0, road, CROSSWALK_DEPTH)))
    return b.build(name)


# ------------------------------------------------------------------------------------- on-ramp
@dataclass(frozen=True)
class OnRampConfig:
    """A one-way main road along +x with an on-ramp joining its rightmost lane.

    :param num_main_lanes: main road lanes.
    :param length_before: [m] main road before the merge area.
    :param merge_length: [m] length of the merge connectors.
    :param length_after: [m] main road after the merge.
    :param ramp_length: [m] x extent of the ramp lane.
    :param ramp_drop: [m] how far below the main road the ramp starts.
    :param lane_width: [m].
    :param speed_limit: [m/s].
    """

    num_main_lanes: int = 2
    length_before: float = 160.0
    merge_length: float = 50.0
    length_after: float = 320.0
    ramp_length: float = 120.0
    ramp_drop: float = 30.0
    lane_width: float = LANE_WIDTH
    speed_limit: float = ARTERIAL_SPEED_LIMIT


MAIN_BEFORE, MERGE_RB, MAIN_AFTER, RAMP_RB = "main_before", "merge", "main_after", "ramp"


@lru_cache(maxsize=32)  # maps are immutable: scenarios with the same layout share one
def on_ramp_merge(config: OnRampConfig, name: str = "on_ramp") -> RoadMap:
    """Build an on-ramp merge. Lane ids: ``main_before_i``, ``merge_i`` (connectors), ``main_after_i``,
    ``ramp_0`` and its connector ``merge_ramp`` into ``main_after_{n-1}``.

    :param config: layout.
    :param name: map name.
    :return: the map.
    """
    b = _Builder()
    n, w = config.num_main_lanes, config.lane_width
    xa, xb = config.length_before, config.length_before + config.merge_length
    xe = xb + config.length_after
    before, after = [], []
    for i in range(n):
        y = -(i + 0.5) * w
        b.add(_lane(f"{MAIN_BEFORE}_{i}", MAIN_BEFORE, _line((0.0, y), (xa, y)), w, config.speed_limit))
        b.add(_lane(f"{MERGE_RB}_{i}", MERGE_RB, _line((xa, y), (xb, y)), w, config.speed_limit, is_connector=True))
        b.add(_lane(f"{MAIN_AFTER}_{i}", MAIN_AFTER, _line((xb, y), (xe, y)), w, config.speed_limit))
        b.link(f"{MAIN_BEFORE}_{i}", f"{MERGE_RB}_{i}")
        b.link(f"{MERGE_RB}_{i}", f"{MAIN_AFTER}_{i}")
        before.append(f"{MAIN_BEFORE}_{i}")
        after.append(f"{MAIN_AFTER}_{i}")
    b.set_neighbours(before)
    b.set_neighbours(after)
    y_ramp = -(n + 0.5) * w
    ramp_start = np.array([xa - config.ramp_length, y_ramp - config.ramp_drop])
    ramp_end = np.array([xa, y_ramp])
    ramp = bezier_curve(ramp_start, np.arctan2(config.ramp_drop, config.ramp_length) * 1.5, ramp_end, 0.0, config.ramp_length / 3.0)
    b.add(_lane(f"{RAMP_RB}_0", RAMP_RB, ramp, w, config.speed_limit))
    merge_end = np.array([xb, -(n - 0.5) * w])
    b.add(
        _lane(
            f"{MERGE_RB}_ramp",
            MERGE_RB,
            bezier_curve(ramp_end, 0.0, merge_end, 0.0, config.merge_length / 2.5),
            w,
            config.speed_limit,
            is_connector=True,
        )
    )
    b.link(f"{RAMP_RB}_0", f"{MERGE_RB}_ramp")
    b.link(f"{MERGE_RB}_ramp", f"{MAIN_AFTER}_{n - 1}")
    return b.build(name)
