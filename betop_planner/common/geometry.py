"""SE2 transforms, oriented boxes and polyline operations, batched over leading axes.

Poses are ``[..., 3]`` arrays (x, y, heading); points are ``[..., 2]``. Every function works on
any number of leading batch dimensions.
"""

from __future__ import annotations

from typing import Tuple

import numpy as np


def wrap_angle(angle: np.ndarray) -> np.ndarray:
    """Wrap angles to [-pi, pi).

    :param angle: angles in radians, any shape.
    :return: wrapped angles, same shape.
    """
    return (np.asarray(angle) + np.pi) % (2.0 * np.pi) - np.pi


def unwrap_heading(heading: np.ndarray, axis: int = -1) -> np.ndarray:
    """Remove 2*pi jumps along an axis, so headings can be differentiated or interpolated.

    :param heading: headings in radians.
    :param axis: the time axis.
    :return: continuous headings.
    """
    return np.unwrap(np.asarray(heading, dtype=np.float64), axis=axis)


def rotation_matrix(theta: np.ndarray) -> np.ndarray:
    """2D rotation matrices.

    :param theta: [...] angles.
    :return: [..., 2, 2] matrices rotating by theta.
    """
    c, s = np.cos(theta), np.sin(theta)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def to_local_points(points: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Express world points in the frame of ``origin``.

    :param points: [..., N, 2] world points.
    :param origin: [..., 3] frame pose (x, y, heading), broadcast against the leading axes of points.
    :return: [..., N, 2] points in the origin's frame.
    """
    origin = np.asarray(origin, dtype=np.float64)
    d = np.asarray(points, dtype=np.float64) - origin[..., None, :2]
    c = np.cos(origin[..., 2])[..., None]
    s = np.sin(origin[..., 2])[..., None]
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1)


def to_global_points(points: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Express points given in the frame of ``origin`` in the world frame.

    :param points: [..., N, 2] local points.
    :param origin: [..., 3] frame pose.
    :return: [..., N, 2] world points.
    """
    origin = np.asarray(origin, dtype=np.float64)
    p = np.asarray(points, dtype=np.float64)
    c = np.cos(origin[..., 2])[..., None]
    s = np.sin(origin[..., 2])[..., None]
    x = c * p[..., 0] - s * p[..., 1] + origin[..., None, 0]
    y = s * p[..., 0] + c * p[..., 1] + origin[..., None, 1]
    return np.stack([x, y], -1)


def to_local_poses(poses: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Express world poses in the frame of ``origin``.

    :param poses: [..., N, 3] world poses.
    :param origin: [..., 3] frame pose.
    :return: [..., N, 3] poses relative to origin, headings wrapped.
    """
    poses = np.asarray(poses, dtype=np.float64)
    xy = to_local_points(poses[..., :2], origin)
    heading = wrap_angle(poses[..., 2] - np.asarray(origin)[..., None, 2])
    return np.concatenate([xy, heading[..., None]], -1)


def to_global_poses(poses: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Express poses given in the frame of ``origin`` in the world frame.

    :param poses: [..., N, 3] local poses.
    :param origin: [..., 3] frame pose.
    :return: [..., N, 3] world poses, headings wrapped.
    """
    poses = np.asarray(poses, dtype=np.float64)
    xy = to_global_points(poses[..., :2], origin)
    heading = wrap_angle(poses[..., 2] + np.asarray(origin)[..., None, 2])
    return np.concatenate([xy, heading[..., None]], -1)


def rotate_vectors(vectors: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """Rotate vectors (velocities, accelerations) by theta.

    :param vectors: [..., 2].
    :param theta: [...] broadcastable to vectors[..., 0].
    :return: [..., 2] rotated vectors.
    """
    v = np.asarray(vectors, dtype=np.float64)
    c, s = np.cos(theta), np.sin(theta)
    return np.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1]], -1)


def box_corners(poses: np.ndarray, length: float | np.ndarray, width: float | np.ndarray) -> np.ndarray:
    """Corners of oriented boxes centred at ``poses``.

    :param poses: [..., 3] box centres.
    :param length: [...] box lengths (broadcast).
    :param width: [...] box widths (broadcast).
    :return: [..., 4, 2] corners: front-left, rear-left, rear-right, front-right.
    """
    poses = np.asarray(poses, dtype=np.float64)
    hl = np.asarray(length, dtype=np.float64) / 2.0
    hw = np.asarray(width, dtype=np.float64) / 2.0
    hl, hw = np.broadcast_arrays(hl, hw)
    local = np.stack(
        [np.stack([hl, hw], -1), np.stack([-hl, hw], -1), np.stack([-hl, -hw], -1), np.stack([hl, -hw], -1)],
        -2,
    )  # [..., 4, 2]
    c = np.cos(poses[..., 2])[..., None]
    s = np.sin(poses[..., 2])[..., None]
    x = c * local[..., 0] - s * local[..., 1] + poses[..., None, 0]
    y = s * local[..., 0] + c * local[..., 1] + poses[..., None, 1]
    return np.stack([x, y], -1)


# ---------------------------------------------------------------------------------------------
# Polylines
# ---------------------------------------------------------------------------------------------


def arc_length(polyline: np.ndarray) -> np.ndarray:
    """Cumulative arc length along a polyline.

    :param polyline: [P, 2] points.
    :return: [P] station of each point, starting at 0.
    """
    polyline = np.asarray(polyline, dtype=np.float64)
    if polyline.ndim != 2 or polyline.shape[0] == 0:
        raise ValueError(f"polyline must be a non-empty [P, 2] array, got shape {polyline.shape}")
    seg = np.linalg.norm(np.diff(polyline[:, :2], axis=0), axis=-1)
    return np.concatenate([[0.0], np.cumsum(seg)])


def path_stations(path: np.ndarray) -> np.ndarray:
    """Arc length along each of a batch of timed paths, strictly increasing.

    :param path: [N, P, 3] poses (x, y, heading).
    :return: [N, P] station of each pose, from 0; each segment counts 1e-9 m more than its length, so
        a path that stands still (a repeated point) still has increasing stations for ``np.interp``.
    """
    seg = np.linalg.norm(np.diff(path[..., :2], axis=-2), axis=-1) + 1e-9  # [N, P-1]
    return np.concatenate([np.zeros(seg.shape[:-1] + (1,)), np.cumsum(seg, axis=-1)], axis=-1)


def poses_at_stations(path: np.ndarray, stations: np.ndarray, at: np.ndarray) -> np.ndarray:
    """Poses of each path at given arc lengths: the path kept, the timing changed.

    :param path: [N, P, 3] poses (x, y, heading).
    :param stations: [N, P] their arc lengths (:func:`path_stations`).
    :param at: [N, T] arc lengths wanted (clamped to each path's ends).
    :return: [N, T, 3], linear in x, y and the unwrapped heading.
    """
    heading = unwrap_heading(path[..., 2], axis=-1)  # [N, P]
    out = np.empty(at.shape + (3,))
    for n in range(len(path)):
        out[n, :, 0] = np.interp(at[n], stations[n], path[n, :, 0])
        out[n, :, 1] = np.interp(at[n], stations[n], path[n, :, 1])
        out[n, :, 2] = np.interp(at[n], stations[n], heading[n])
    return out


def polyline_headings(polyline: np.ndarray) -> np.ndarray:
    """Heading of a polyline at each of its points (forward difference, last repeats).

    :param polyline: [P, 2] points, P >= 2.
    :return: [P] headings.
    """
    polyline = np.asarray(polyline, dtype=np.float64)
    if polyline.shape[0] < 2:
        raise ValueError("a polyline needs at least two points to have a heading")
    d = np.diff(polyline[:, :2], axis=0)
    h = np.arctan2(d[:, 1], d[:, 0])
    return np.concatenate([h, h[-1:]])


def interpolate_polyline(polyline: np.ndarray, stations: float | np.ndarray) -> np.ndarray:
    """Poses at given stations along a polyline (clamped to its ends).

    :param polyline: [P, 2] points.
    :param stations: [...] arc-length positions.
    :return: [..., 3] (x, y, heading) at each station.
    """
    polyline = np.asarray(polyline, dtype=np.float64)
    s = arc_length(polyline)
    stations = np.clip(np.asarray(stations, dtype=np.float64), 0.0, s[-1])
    idx = np.clip(np.searchsorted(s, stations, side="right") - 1, 0, len(s) - 2)
    seg_len = np.maximum(s[idx + 1] - s[idx], 1e-9)
    t = ((stations - s[idx]) / seg_len)[..., None]
    xy = polyline[idx] * (1.0 - t) + polyline[idx + 1] * t
    d = polyline[idx + 1] - polyline[idx]
    heading = np.arctan2(d[..., 1], d[..., 0])
    return np.concatenate([xy, heading[..., None]], -1)


def resample_polyline(polyline: np.ndarray, num_points: int | None = None, spacing: float | None = None) -> np.ndarray:
    """Resample a polyline to a fixed count of evenly spaced points or to a fixed spacing.

    :param polyline: [P, 2] points.
    :param num_points: number of output points (>= 2); exclusive with ``spacing``.
    :param spacing: [m] distance between output points; the last point is kept.
    :return: [Q, 2] points.
    """
    if (num_points is None) == (spacing is None):
        raise ValueError("give exactly one of num_points or spacing")
    s = arc_length(polyline)
    if num_points is not None:
        if num_points < 2:
            raise ValueError(f"num_points must be >= 2, got {num_points}")
        stations = np.linspace(0.0, s[-1], num_points)
    else:
        assert spacing is not None  # exactly one of the two is given (checked above)
        if spacing <= 0:
            raise ValueError(f"spacing must be positive, got {spacing}")
        stations = np.arange(0.0, s[-1], spacing)
        stations = np.append(stations, s[-1]) if s[-1] - stations[-1] > 1e-6 else stations
        if len(stations) < 2:
            stations = np.array([0.0, s[-1]])
    return interpolate_polyline(polyline, stations)[..., :2]


def project_points(polyline: np.ndarray, points: np.ndarray) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Project points onto a polyline (nearest point over all segments).

    :param polyline: [P, 2] points, P >= 2.
    :param points: [..., 2] query points.
    :return: (station [...], signed lateral offset [...] (left positive), segment heading [...]).
    """
    polyline = np.asarray(polyline, dtype=np.float64)
    pts = np.asarray(points, dtype=np.float64)
    if polyline.shape[0] < 2:
        raise ValueError("cannot project onto a polyline with fewer than two points")
    a = polyline[:-1]  # [S, 2]
    d = polyline[1:] - a  # [S, 2]
    seg_len2 = np.maximum((d * d).sum(-1), 1e-12)  # [S]
    rel = pts[..., None, :] - a  # [..., S, 2]
    t = np.clip((rel * d).sum(-1) / seg_len2, 0.0, 1.0)  # [..., S]
    closest = a + t[..., None] * d  # [..., S, 2]
    dist2 = ((pts[..., None, :] - closest) ** 2).sum(-1)  # [..., S]
    best = np.argmin(dist2, axis=-1)  # [...]
    s = arc_length(polyline)
    tb = np.take_along_axis(t, best[..., None], -1)[..., 0]
    seg = np.sqrt(seg_len2)
    station = s[best] + tb * seg[best]
    db = d[best]  # [..., 2]
    relb = np.take_along_axis(rel, best[..., None, None].repeat(2, -1), -2)[..., 0, :]
    cross = db[..., 0] * relb[..., 1] - db[..., 1] * relb[..., 0]
    lateral = np.sign(cross) * np.sqrt(np.take_along_axis(dist2, best[..., None], -1)[..., 0])
    heading = np.arctan2(db[..., 1], db[..., 0])
    return station, lateral, heading


def offset_polyline(polyline: np.ndarray, offset: float) -> np.ndarray:
    """Shift a polyline sideways (left positive) along its point normals.

    :param polyline: [P, 2] points.
    :param offset: [m] lateral offset.
    :return: [P, 2] shifted points.
    """
    polyline = np.asarray(polyline, dtype=np.float64)
    h = polyline_headings(polyline)
    # average the headings of adjacent segments so corners are shifted along their bisector
    hd = np.concatenate([h[:1], h[:-1]])
    mean_h = np.arctan2(np.sin(h) + np.sin(hd), np.cos(h) + np.cos(hd))
    normal = np.stack([-np.sin(mean_h), np.cos(mean_h)], -1)
    return polyline + offset * normal
