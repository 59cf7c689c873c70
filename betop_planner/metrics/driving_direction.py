"""``driving_direction_compliance``: how far ego drives against its lane's direction within 1 s.

Source: ``nuplan/planning/metrics/evaluation_metrics/common/driving_direction_compliance.py``
(``_extract_metric``, ``compute``) with ``high_level/driving_direction_compliance_statistics.yaml``
(compliance threshold 2 m, violation threshold 6 m, horizon 1 s).

Per sample, progress is the change of the centre's projection (arc length) onto the baseline of
the first lane ego's centre is assigned to, 0 on the first sample in a lane, off lanes, and - a
nuPlan quirk kept here - whenever the projection is exactly 0. Progress is summed over sliding
windows of ``n + 1`` samples with ``n = int(horizon / mean step)`` (11 samples at 10 Hz). With
``m = |min window sum|``: score 1 when ``m < 2``, 0.5 when ``m < 6``, else 0.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import List

import numpy as np

from betop_planner.metrics.route import MapQueries, RouteObjects
from betop_planner.metrics.samples import MICROSECONDS_PER_SECOND


@dataclass(frozen=True)
class DrivingDirectionConfig:
    """:param compliance_threshold: [m]. :param violation_threshold: [m]. :param time_horizon: [s]."""

    compliance_threshold: float = 2.0
    violation_threshold: float = 6.0
    time_horizon: float = 1.0


def progress_along_baselines(queries: MapQueries, points: np.ndarray, route: List[RouteObjects]) -> np.ndarray:
    """Per-sample progress along the assigned lane's baseline (nuPlan's ``progress_along_baseline``).

    :param queries: map lookups.
    :param points: [S, 2] ego centres.
    :param route: per-sample route objects of the centre.
    :return: [S] progress [m].
    """
    points = np.asarray(points, dtype=np.float64)
    first = np.array([r[0] if r else -1 for r in route])  # [S]
    dist = np.zeros(len(points))
    on = first >= 0
    if on.any():
        dist[on] = queries.locate(first[on], points[on])
    progress = np.zeros(len(points))
    prev_id = first[0] if first[0] >= 0 else None
    prev_dist = None
    for i in range(len(points)):
        if first[i] < 0:
            continue
        if prev_id is not None and first[i] == prev_id:
            if prev_dist is not None and dist[i]:
                progress[i] = dist[i] - prev_dist
            prev_dist = dist[i]
        else:
            prev_dist = None
            prev_id = first[i]
    return progress


def driving_direction_compliance(
    queries: MapQueries,
    points: np.ndarray,
    route: List[RouteObjects],
    timestamps_us: np.ndarray,
    config: DrivingDirectionConfig = DrivingDirectionConfig(),
) -> float:
    """Score of one run.

    :param queries: map lookups.
    :param points: [S, 2] ego centres.
    :param route: per-sample route objects of the centre.
    :param timestamps_us: [S] sample times.
    :param config: thresholds.
    :return: 1.0, 0.5 or 0.0.
    """
    progress = progress_along_baselines(queries, points, route)
    n = int(config.time_horizon * MICROSECONDS_PER_SECOND / np.mean(np.diff(timestamps_us)))
    csum = np.concatenate([[0.0], np.cumsum(progress)])
    idx = np.arange(len(progress))
    window = csum[idx + 1] - csum[np.maximum(0, idx - n)]  # sum of progress[max(0, i-n) : i+1]
    worst = abs(float(window.min()))
    if worst < config.compliance_threshold:
        return 1.0
    if worst < config.violation_threshold:
        return 0.5
    return 0.0
