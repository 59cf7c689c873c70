"""Lane rails of the reactive agents, as nuPlan's ``IDMAgent`` builds and rides them.

A rail is nuPlan's ``InterpolatedPath`` over a lane's baseline: the centreline's own points, each
with the heading towards its successor (the last one repeats the one before), positions and the
unwrapped headings interpolated linearly in arc length. Its construction follows
``create_path_from_se2``, including that function's drop of the final point (it zips the states
with a mask one shorter), so a rail ends one centreline point before its last lane's end. Also here:
the starting lane of a vehicle, its snapped pose, the successor curvature nuPlan compares, the
pieces of a rail that nuPlan buffers (path to go, projected footprint), and box polygons.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Optional

import numpy as np
import shapely
from shapely.geometry import LineString

from betop_planner.common.geometry import box_corners, wrap_angle
from betop_planner.maps.map_model import Lane, RoadMap

#: [m] arc length between the three points of nuPlan's curvature estimate (``distance_for_curvature_estimation``)
CURVATURE_ESTIMATION_DISTANCE = 2.0
#: [m] arc length to the point that gives a snapped pose its heading (``distance_for_heading_estimation``)
HEADING_ESTIMATION_DISTANCE = 0.5
#: nuPlan's threshold on the squared-area term below which three points count as aligned (zero curvature)
ALIGNED_SURFACE = 1e-6


@dataclass(frozen=True)
class Rail:
    """A path an agent rides (nuPlan's ``InterpolatedPath``).

    :param xy: [P, 2] points, P >= 2.
    :param heading: [P] unwrapped headings at the points [rad].
    :param station: [P] arc length at the points [m], strictly increasing.
    """

    xy: np.ndarray
    heading: np.ndarray
    station: np.ndarray

    @property
    def end(self) -> float:
        """:return: [m] arc length at the last point."""
        return float(self.station[-1])

    def at(self, progress: np.ndarray) -> np.ndarray:
        """:param progress: [Q] arc lengths, within [0, end]. :return: [Q, 3] interpolated (x, y, heading)."""
        q = np.asarray(progress, dtype=np.float64)
        x = np.interp(q, self.station, self.xy[:, 0])
        y = np.interp(q, self.station, self.xy[:, 1])
        h = wrap_angle(np.interp(q, self.station, self.heading))
        return np.stack([x, y, h], -1)

    def poses(self) -> np.ndarray:
        """:return: [P, 3] the rail's own points with their (wrapped) headings."""
        return np.concatenate([self.xy, wrap_angle(self.heading)[:, None]], -1)


def baseline_poses(centerline: np.ndarray) -> np.ndarray:
    """A baseline's discrete path (nuPlan's ``extract_discrete_polyline``).

    :param centerline: [P, 2] points.
    :return: [P, 3] the points, each with the heading towards the next (the last repeats the one before).
    """
    c = np.asarray(centerline, dtype=np.float64)
    d = np.diff(c, axis=0)
    h = np.arctan2(d[:, 1], d[:, 0])
    return np.concatenate([c, np.append(h, h[-1])[:, None]], -1)


def rail_from_poses(poses: np.ndarray) -> Rail:
    """nuPlan's ``create_path_from_se2``: arc length from the points, a point dropped when the next
    one repeats it, and the last point dropped (the function zips the states with the one-shorter mask).

    :param poses: [P, 3] (x, y, heading), P >= 2.
    :return: the rail. Where nuPlan would be left with one point (and fail), the last point stays.
    """
    p = np.asarray(poses, dtype=np.float64)
    step = np.linalg.norm(np.diff(p[:, :2], axis=0), axis=-1)  # [P-1]
    station = np.concatenate([[0.0], np.cumsum(step)])
    keep = np.append(~np.isclose(step, 0.0), False)  # [P]: point i stays unless i + 1 repeats it; the last never
    if keep.sum() < 2:
        keep[-1] = True
    return Rail(p[keep, :2].copy(), np.unwrap(p[keep, 2]), station[keep])


def path_to_go(rail: Rail, progress: float) -> np.ndarray:
    """nuPlan's ``trim_path_up_to_progress``.

    :param rail: the rail.
    :param progress: [m] within [0, end].
    :return: [K, 3] the pose at ``progress``, then the rail's points beyond it; with no point
        beyond, the rail's last two points.
    """
    beyond = rail.station > progress
    if not beyond.any():
        return rail.poses()[-2:]
    return np.concatenate([rail.at(np.array([progress])), rail.poses()[beyond]])


def rail_piece(rail: Rail, start: float, stop: float) -> np.ndarray:
    """nuPlan's ``trim_path``.

    :param rail: the rail.
    :param start: [m] within [0, end].
    :param stop: [m] within [start, end].
    :return: [K, 2] the points at ``start`` and ``stop`` with the rail's points strictly between;
        with no point beyond ``start`` the rail's last two points, with none before ``stop`` its first two.
    """
    if not (rail.station > start).any():
        return rail.xy[-2:]
    if not (rail.station < stop).any():
        return rail.xy[:2]
    ends = rail.at(np.array([start, stop]))[:, :2]
    inner = (rail.station > start) & (rail.station < stop)
    # nuPlan slices [first beyond start : last before stop + 1]: empty when no point lies strictly between
    return np.concatenate([ends[:1], rail.xy[inner], ends[1:]])


def baseline_curvature_at_start(centerline: np.ndarray) -> float:
    """nuPlan's ``estimate_curvature_along_path(baseline, 0, 2 m)``: the signed curvature of the
    circle through the baseline's points at 0, 2 and 4 m (at 0, half and all of it when shorter than 4 m).

    :param centerline: [P, 2] points.
    :return: [1/m] signed curvature; 0 where the three points are (almost) aligned.
    """
    line = LineString(np.asarray(centerline, dtype=np.float64))
    d = CURVATURE_ESTIMATION_DISTANCE
    arcs = (0.0, line.length / 2.0, line.length) if line.length < 2.0 * d else (0.0, d, 2.0 * d)
    p1, p2, p3 = (line.interpolate(s) for s in arcs)
    a, b, c = p1.distance(p2), p2.distance(p3), p3.distance(p1)
    surface_2 = (a + (b + c)) * (c - (a - b)) * (c + (a - b)) * (a + (b - c))  # Heron, as nuPlan orders it
    if surface_2 < ALIGNED_SURFACE:
        return 0.0
    den = a * b * c
    curvature = np.sqrt(surface_2) / den if not np.isclose(den, 0.0) else 0.0  # 4 * (sqrt(s2) / 4) / den
    side = np.sign((p2.x - p1.x) * (p3.y - p1.y) - (p2.y - p1.y) * (p3.x - p1.x))
    return float(side * curvature)


def snapped_pose(centerline: np.ndarray, point: np.ndarray) -> np.ndarray:
    """nuPlan's ``get_nearest_pose_from_position``: the nearest point of the baseline, heading towards
    the point 0.5 m further along (from 0.5 m back at the baseline's end).

    :param centerline: [P, 2] points.
    :param point: [2] position.
    :return: [3] (x, y, heading).
    """
    line = LineString(np.asarray(centerline, dtype=np.float64))
    s = line.project(shapely.Point(float(point[0]), float(point[1])))
    p1 = line.interpolate(s)
    p2 = line.interpolate(s + HEADING_ESTIMATION_DISTANCE)
    if p1.equals(p2):  # at the end: the heading from 0.5 m back
        back = line.interpolate(s - HEADING_ESTIMATION_DISTANCE)
        return np.array([p1.x, p1.y, np.arctan2(p1.y - back.y, p1.x - back.x)])
    return np.array([p1.x, p1.y, np.arctan2(p2.y - p1.y, p2.x - p1.x)])


def starting_lane(
    road_map: RoadMap,
    pose: np.ndarray,
    wrap_heading: bool = True,
    connectors_at: Optional[Callable[[np.ndarray], bool]] = None,
) -> Optional[Lane]:
    """The lane an agent starts on (nuPlan's ``get_starting_segment``).

    Lanes are preferred to lane connectors; among those containing the centre the one whose
    direction (its snapped pose's heading) is closest to the agent's heading wins.

    :param road_map: the map.
    :param pose: [3] box-centre pose.
    :param wrap_heading: compare the heading difference wrapped to [-pi, pi); nuPlan compares the
        raw difference, so an agent heading -pi on a connector pointing +pi counts as 2 pi off.
    :param connectors_at: where a connector may be the start (nuPlan: only inside an intersection);
        None: wherever the centre is on no lane.
    :return: the lane, or None when the centre is on no lane.
    """
    containing = road_map.lanes_containing(pose[:2])
    lanes = [ln for ln in containing if not ln.is_connector]
    if not lanes and (connectors_at is None or connectors_at(pose[:2])):
        lanes = [ln for ln in containing if ln.is_connector]
    if not lanes:
        return None
    diff = np.array([snapped_pose(ln.centerline, pose[:2])[2] - pose[2] for ln in lanes])
    return lanes[int(np.argmin(np.abs(wrap_angle(diff) if wrap_heading else diff)))]


def box_polygons(poses: np.ndarray, sizes: np.ndarray) -> np.ndarray:
    """:param poses: [K, 3] centres. :param sizes: [K, 2] (length, width). :return: [K] shapely polygons."""
    if len(poses) == 0:
        return np.zeros(0, dtype=object)
    corners = box_corners(poses, sizes[:, 0], sizes[:, 1])  # [K, 4, 2]
    return shapely.polygons(corners)
