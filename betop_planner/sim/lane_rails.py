"""Lane rails of the reactive agents: the starting lane of a vehicle, thinned centrelines, the
successor with the least curvature, batched interpolation along padded paths, and box polygons."""

from __future__ import annotations

from typing import Optional

import numpy as np
import shapely

from betop_planner.common.geometry import box_corners, project_points, wrap_angle
from betop_planner.maps.map_model import Lane, RoadMap

JUNCTION_EPS = 1e-3  # [m] consecutive path points closer than this are one point
SIMPLIFY_TOLERANCE = 0.01  # [m] largest deviation when thinning path polylines before buffering


def interpolate_padded_polylines(points: np.ndarray, stations: np.ndarray, counts: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Batched :func:`~betop_planner.common.geometry.interpolate_polyline` over polylines of different lengths.

    Polylines are padded to a common length P; padded entries repeat the last point and station.

    :param points: [A, P, 2] points.
    :param stations: [A, P] cumulative arc length (non-decreasing).
    :param counts: [A] real point count of each polyline, >= 2.
    :param query: [A, Q] stations to sample (clamped to each polyline).
    :return: [A, Q, 3] (x, y, heading of the segment) at each query.
    """
    n, width = stations.shape
    rows = np.arange(n)[:, None]  # [A, 1]
    last = stations[rows[:, 0], counts - 1][:, None]  # [A, 1]
    q = np.clip(query, 0.0, last)  # [A, Q]
    # one sorted search over all rows: offset row a's stations by a * (longest polyline + 1)
    offset = (float(stations.max()) + 1.0) * rows if n else rows  # [A, 1]
    idx = np.searchsorted((stations + offset).ravel(), (q + offset).ravel(), side="right").reshape(q.shape)
    idx = np.clip(idx - 1 - rows * width, 0, (counts - 2)[:, None])  # [A, Q] segment of each query
    s0, s1 = stations[rows, idx], stations[rows, idx + 1]
    p0, p1 = points[rows, idx], points[rows, idx + 1]  # [A, Q, 2]
    t = ((q - s0) / np.maximum(s1 - s0, 1e-9))[..., None]
    d = p1 - p0
    return np.concatenate([p0 * (1.0 - t) + p1 * t, np.arctan2(d[..., 1], d[..., 0])[..., None]], -1)


def start_curvature(lane: Lane) -> float:
    """:param lane: a lane. :return: [1/m] absolute curvature at the start of its centreline."""
    c = lane.centerline
    if len(c) < 3:
        return 0.0
    h = np.arctan2(np.diff(c[:3, 1]), np.diff(c[:3, 0]))  # [2]
    ds = float(np.linalg.norm(c[2] - c[0])) / 2.0
    return abs(float(wrap_angle(h[1] - h[0]))) / max(ds, 1e-6)


def starting_lane(road_map: RoadMap, pose: np.ndarray) -> Optional[Lane]:
    """The lane an agent starts on (nuPlan's ``get_starting_segment``).

    Lanes are preferred to lane connectors; among those containing the centre the one whose
    direction is closest to the agent's heading wins (the difference wrapped to [-pi, pi), which
    nuPlan omits).

    :param road_map: the map.
    :param pose: [3] box-centre pose.
    :return: the lane, or None when the centre is on no lane.
    """
    containing = road_map.lanes_containing(pose[:2])
    lanes = [ln for ln in containing if not ln.is_connector] or [ln for ln in containing if ln.is_connector]
    if not lanes:
        return None
    misalignment = [abs(float(wrap_angle(project_points(ln.centerline, pose[:2])[2] - pose[2]))) for ln in lanes]
    return lanes[int(np.argmin(misalignment))]


def thin_polyline(polyline: np.ndarray, tolerance: float = SIMPLIFY_TOLERANCE) -> np.ndarray:
    """Drop the points of a polyline that lie within ``tolerance`` of the thinned line (Douglas-Peucker).

    Lane centrelines come densely sampled; agents ride thinned copies, which makes every
    per-step geometric operation (buffering, interpolation) several times cheaper while moving no
    point by more than ``tolerance``.

    :param polyline: [P, 2] points.
    :param tolerance: [m] largest deviation.
    :return: [Q <= P, 2] points, the ends kept.
    """
    line = shapely.simplify(shapely.linestrings(np.asarray(polyline, dtype=np.float64)), tolerance, preserve_topology=False)
    out = shapely.get_coordinates(line)
    return out if len(out) >= 2 else np.asarray(polyline, dtype=np.float64)[[0, -1]]


def box_polygons(poses: np.ndarray, sizes: np.ndarray) -> np.ndarray:
    """:param poses: [K, 3] centres. :param sizes: [K, 2] (length, width). :return: [K] shapely polygons."""
    if len(poses) == 0:
        return np.zeros(0, dtype=object)
    corners = box_corners(poses, sizes[:, 0], sizes[:, 1])  # [K, 4, 2]
    return shapely.polygons(corners)
