"""``speed_limit_compliance``: nuPlan's over-speed score.

Source: ``nuplan/planning/metrics/evaluation_metrics/common/speed_limit_compliance.py``
(``SpeedLimitViolationExtractor._get_speed_limit_violation``,
``SpeedLimitComplianceStatistics._compute_violation_metric_score``, ``compute_score``) with
``high_level/speed_limit_compliance_statistics.yaml`` (``max_overspeed_value_threshold`` 2.23 m/s).

Per sample the limit is the assigned lane's, or for connectors the largest limit among the
connectors' successors and predecessors; samples off lanes or with an unknown limit count as no
violation. With over-speed ``o_t = max(0, speed_t - limit_t)``:
``score = 1`` without violations, else ``max(0, 1 - sum(o_t) * dt / (2.23 * duration))`` where
``duration`` is the time from the first to the last sample.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import List, Optional, cast

import numpy as np

from betop_planner.metrics.route import MapQueries, RouteObjects
from betop_planner.metrics.samples import MICROSECONDS_PER_SECOND

MIN_OVERSPEED_THRESHOLD = 1e-3  # nuPlan's guard against a zero threshold


@dataclass(frozen=True)
class SpeedLimitConfig:
    """:param max_overspeed_value_threshold: [m/s] over-speed that, held for the whole scenario, scores 0."""

    max_overspeed_value_threshold: float = 2.23


def _limit(queries: MapQueries, objs: RouteObjects) -> Optional[float]:
    if not objs:
        return None
    if not queries.is_connector[objs[0]]:
        limits = [queries.speed_limits[objs[0]]]
    else:
        limits = [queries.speed_limits[e] for o in objs for e in sorted(queries.successors[o] | queries.predecessors[o])]
    # an unknown limit anywhere (None) means no check; a connector without neighbours cannot be checked either
    if not limits or not all(limits):
        return None
    return float(max(cast(List[float], limits)))  # cast: all() above leaves no None


def overspeed(queries: MapQueries, speed: np.ndarray, route: List[RouteObjects]) -> np.ndarray:
    """:param queries: map lookups. :param speed: [S] ego speed. :param route: per-sample centre route objects.
    :return: [S] over-speed [m/s], 0 where not violating."""
    limits = np.array([np.nan if (lim := _limit(queries, r)) is None else lim for r in route])
    over = np.asarray(speed, dtype=np.float64) - limits
    return np.where(np.isfinite(over) & (over > 0), over, 0.0)


def speed_limit_compliance(
    queries: MapQueries,
    speed: np.ndarray,
    route: List[RouteObjects],
    timestamps_us: np.ndarray,
    config: SpeedLimitConfig = SpeedLimitConfig(),
) -> float:
    """Score of one run.

    :param queries: map lookups.
    :param speed: [S] ego speed.
    :param route: per-sample route objects of ego's centre.
    :param timestamps_us: [S] sample times.
    :param config: threshold.
    :return: score in [0, 1].
    """
    over = overspeed(queries, speed, route)
    if not (over > 0).any():
        return 1.0
    ts = np.asarray(timestamps_us, dtype=np.float64)
    dt = float(np.mean(np.diff(ts))) / MICROSECONDS_PER_SECOND
    duration = float(ts[-1] - ts[0]) / MICROSECONDS_PER_SECOND
    if duration <= 0:
        return 1.0
    threshold = max(config.max_overspeed_value_threshold, MIN_OVERSPEED_THRESHOLD)
    return float(max(0.0, 1.0 - over.sum() * dt / (threshold * duration)))
