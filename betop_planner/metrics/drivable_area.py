"""``drivable_area_compliance``: nuPlan's off-road check with its 0.3 m tolerance.

Source: ``nuplan/planning/metrics/evaluation_metrics/common/drivable_area_compliance.py``
(``not_in_drivable_area_with_route_object``, ``is_corner_far_from_drivable_area``,
``compute_violation_for_iteration``, ``compute_score``) with
``high_level/drivable_area_compliance_statistics.yaml`` (``max_violation_threshold`` 0.3 m).

A footprint corner is outside when no lane / connector holds it (the lane-change metric's corner
route) and it is not in the drivable-area layer. The score is 0 as soon as one outside corner is
0.3 m or more from the drivable area, unless it is within 0.3 m of a lane ego's centre is
assigned to. Our drivable-area layer is :attr:`RoadMap.drivable_area` (roadblocks plus extra
areas, buffered by 5 cm to close slivers between lanes); distances are taken to it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import List

import numpy as np
import shapely

from betop_planner.metrics.route import MapQueries, RouteObjects


@dataclass(frozen=True)
class DrivableAreaConfig:
    """:param max_violation_threshold: [m] tolerated distance of a corner from the drivable area."""

    max_violation_threshold: float = 0.3


def drivable_area_compliance(
    queries: MapQueries,
    corners: np.ndarray,
    corners_route: List[List[RouteObjects]],
    center_route: List[RouteObjects],
    config: DrivableAreaConfig = DrivableAreaConfig(),
) -> float:
    """Score of one run.

    :param queries: map lookups.
    :param corners: [S, 4, 2] footprint corners.
    :param corners_route: per sample, the route objects of each corner.
    :param center_route: per sample, the route objects of ego's centre.
    :param config: tolerance.
    :return: 1.0 compliant, 0.0 not.
    """
    corners = np.asarray(corners, dtype=np.float64)
    no_lane = np.array([[len(objs) == 0 for objs in per] for per in corners_route], dtype=bool)  # [S, 4]
    in_area = queries.in_drivable_area(corners)  # [S, 4]
    outside = no_lane & ~in_area
    for s, c in zip(*np.nonzero(outside)):
        pt = shapely.points(corners[s, c])
        if center_route[s]:
            near_lane = min(float(shapely.distance(queries.polygons[o], pt)) for o in center_route[s])
            if near_lane < config.max_violation_threshold:
                continue
        if float(shapely.distance(queries.drivable_area, pt)) >= config.max_violation_threshold:
            return 0.0
    return 1.0
