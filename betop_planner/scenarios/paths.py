"""Reference paths of simulated actors: a polyline sampled every metre with stations, smooth
headings, a curvature-aware speed profile and the controls (traffic lights, stop signs) along it.

Stations are arc length along the path; a path is extended straight past its end so that an
actor leaving the map never runs out of geometry before it is marked invalid.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence, Tuple

import numpy as np

from betop_planner.common.geometry import arc_length, resample_polyline, unwrap_heading, wrap_angle
from betop_planner.maps.map_model import MapError, RoadMap

PATH_SPACING = 1.0  # [m]
PATH_EXTENSION = 60.0  # [m] straight run appended past the end of the last lane
MAX_LATERAL_ACCEL = 2.0  # [m/s^2] comfortable lateral acceleration in curves
PROFILE_DECEL = 1.5  # [m/s^2] deceleration the speed profile allows ahead of curves
MIN_CURVE_SPEED = 3.0  # [m/s]


@dataclass(frozen=True)
class PathControl:
    """A rule acting at a station of a path.

    :param station: [m] station of the stop line (start of the governed connector).
    :param lane_id: connector it guards.
    :param kind: 'traffic_light' or 'stop_sign'.
    """

    station: float
    lane_id: str
    kind: str


@dataclass(frozen=True)
class ActorPath:
    """A sampled reference path.

    :param key: identity (the lane ids joined, or a given name); equal keys mean the same geometry.
    :param points: [P, 2] samples every ~PATH_SPACING metres, extension included.
    :param stations: [P] arc length of the samples.
    :param headings: [P] smooth (unwrapped) heading at each sample.
    :param speed_limit: [P] legal speed at each sample [m/s].
    :param curve_speed: [P] speed the geometry allows at each sample, with braking ahead of curves.
    :param length: [m] length before the extension (the actor leaves the scene past it).
    :param lane_ids: lanes the path follows, in order.
    :param lane_starts: [L] station where each lane begins.
    :param controls: stop lines along the path, by station.
    """

    key: str
    points: np.ndarray
    stations: np.ndarray
    headings: np.ndarray
    speed_limit: np.ndarray
    curve_speed: np.ndarray
    length: float
    lane_ids: Tuple[str, ...]
    lane_starts: np.ndarray
    controls: Tuple[PathControl, ...]

    def pose_at(self, station: float | np.ndarray, offset: float | np.ndarray = 0.0, offset_slope: float | np.ndarray = 0.0) -> np.ndarray:
        """Pose at stations, shifted sideways.

        :param station: [...] stations.
        :param offset: [...] lateral offset (left positive).
        :param offset_slope: [...] d(offset)/d(station), tilts the heading.
        :return: [..., 3] (x, y, heading).
        """
        s = np.clip(np.asarray(station, dtype=np.float64), 0.0, self.stations[-1])
        x = np.interp(s, self.stations, self.points[:, 0])
        y = np.interp(s, self.stations, self.points[:, 1])
        h = np.interp(s, self.stations, self.headings)
        off = np.asarray(offset, dtype=np.float64)
        x = x - np.sin(h) * off
        y = y + np.cos(h) * off
        heading = wrap_angle(h + np.arctan(np.asarray(offset_slope, dtype=np.float64)))
        return np.stack(np.broadcast_arrays(x, y, heading), -1)

    def lane_at(self, station: float) -> str:
        """:param station: [m]. :return: id of the lane holding that station (the last lane past the end)."""
        k = int(np.searchsorted(self.lane_starts, station, side="right") - 1)
        return self.lane_ids[max(k, 0)]


def _curve_speed(points: np.ndarray, stations: np.ndarray, headings: np.ndarray) -> np.ndarray:
    """Speed allowed by curvature, smoothed backwards so actors brake before a curve."""
    ds = np.maximum(np.gradient(stations), 1e-6)
    kappa = np.abs(np.gradient(headings)) / ds
    # curvature averaged over a few metres, so sampling noise does not set the speed
    kappa = np.convolve(kappa, np.ones(5) / 5.0, mode="same")
    v = np.sqrt(MAX_LATERAL_ACCEL / np.maximum(kappa, 1e-6))
    v = np.maximum(v, MIN_CURVE_SPEED)
    for k in range(len(v) - 2, -1, -1):
        v[k] = min(v[k], np.sqrt(v[k + 1] ** 2 + 2.0 * PROFILE_DECEL * (stations[k + 1] - stations[k])))
    return v


def build_path(
    road_map: Optional[RoadMap],
    lane_ids: Sequence[str] = (),
    polyline: Optional[np.ndarray] = None,
    speed_limit: Optional[float] = None,
    key: Optional[str] = None,
    extension: float = PATH_EXTENSION,
) -> ActorPath:
    """Build a reference path along consecutive lanes, or along a free polyline (pedestrians).

    :param road_map: the map (needed with lane_ids).
    :param lane_ids: consecutive lanes (each a successor of the previous one).
    :param polyline: [P, 2] free path, used instead of lanes.
    :param speed_limit: [m/s] overrides the lanes' limits (required for a free polyline).
    :param key: identity; defaults to the lane ids joined by '|'.
    :param extension: [m] straight extension past the end.
    :return: the path.
    """
    lane_ids = tuple(lane_ids)
    if polyline is None:
        if road_map is None or not lane_ids:
            raise MapError("a lane path needs a map and at least one lane id")
        for a, b in zip(lane_ids[:-1], lane_ids[1:]):
            if b not in road_map.lane(a).successors:
                raise MapError(f"lane '{b}' is not a successor of '{a}'")
        base = road_map.lane_path_centerline(lane_ids)
        lane_lengths = [road_map.lane(i).length for i in lane_ids]
        limits = [road_map.lane(i).speed_limit for i in lane_ids]
    else:
        base = np.asarray(polyline, dtype=np.float64)
        if speed_limit is None:
            raise MapError("a free path needs a speed limit")
        lane_lengths, limits = [float(arc_length(base)[-1])], [speed_limit]
    base = resample_polyline(base, spacing=PATH_SPACING)
    length = float(arc_length(base)[-1])
    d = base[-1] - base[-2]
    d = d / max(np.linalg.norm(d), 1e-9)
    ext = base[-1] + d * np.arange(PATH_SPACING, extension + 1e-9, PATH_SPACING)[:, None]
    points = np.concatenate([base, ext])
    stations = arc_length(points)
    seg_h = np.arctan2(np.diff(points[:, 1]), np.diff(points[:, 0]))
    seg_h = unwrap_heading(seg_h)
    # vertex headings: mean of the adjacent segments, so interpolated headings are continuous
    headings = np.concatenate([seg_h[:1], (seg_h[:-1] + seg_h[1:]) / 2.0, seg_h[-1:]])
    lane_starts = np.concatenate([[0.0], np.cumsum(lane_lengths)[:-1]])
    limit = np.full(len(points), np.nan)
    for start, ln, lim in zip(lane_starts, lane_lengths, limits):
        value = speed_limit if speed_limit is not None else lim
        limit[(stations >= start - 1e-6)] = np.nan if value is None else value
    limit = np.where(np.isfinite(limit), limit, np.nanmax(np.append(limit, 1.0)))
    controls = []
    if polyline is None:
        assert road_map is not None  # a lane path without a map raised above
        stop_kinds = {s.lane_id: s.kind for s in road_map.stop_lines.values()}
        for start, lid in zip(lane_starts, lane_ids):
            lane = road_map.lane(lid)
            if lane.has_traffic_light:
                controls.append(PathControl(float(start), lid, "traffic_light"))
            elif stop_kinds.get(lid) == "stop_sign":
                controls.append(PathControl(float(start), lid, "stop_sign"))
    return ActorPath(
        key=key if key is not None else "|".join(lane_ids),
        points=points,
        stations=stations,
        headings=headings,
        speed_limit=limit,
        curve_speed=_curve_speed(points, stations, headings),
        length=length,
        lane_ids=lane_ids,
        lane_starts=lane_starts,
        controls=tuple(controls),
    )


def project_onto_samples(
    points: np.ndarray, headings: np.ndarray, stations: np.ndarray, query: np.ndarray
) -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Project query points onto windows of densely sampled paths: nearest sample, then along
    its tangent (exact on straight stretches, within centimetres on 1 m samples of curves).

    :param points: [B, K, 2] path samples of each window.
    :param headings: [B, K] headings at the samples.
    :param stations: [B, K] stations of the samples.
    :param query: [B, Q, 2] points to project onto window b.
    :return: station [B, Q], lateral offset [B, Q] (left positive), path heading [B, Q],
        sample index [B, Q] within the window.
    """
    d2 = (query**2).sum(-1)[..., None] - 2.0 * np.matmul(query, np.swapaxes(points, 1, 2)) + (points**2).sum(-1)[:, None, :]  # [B, Q, K]
    best = np.argmin(d2, axis=-1)  # [B, Q]
    rows = np.arange(points.shape[0])[:, None]
    r = query - points[rows, best]  # [B, Q, 2]
    h = headings[rows, best]
    c, s = np.cos(h), np.sin(h)
    station = stations[rows, best] + c * r[..., 0] + s * r[..., 1]
    lateral = c * r[..., 1] - s * r[..., 0]
    return station, lateral, h, best
