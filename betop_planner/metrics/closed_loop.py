"""nuPlan's closed-loop score (CLS-NR / CLS-R) of one run.

Sources: the metric list of
``script/config/common/simulation_metric/simulation_closed_loop_{non,}reactive_agents.yaml`` and
the aggregator ``nuplan/planning/metrics/aggregator/weighted_average_metric_aggregator.py``
(``_compute_scenario_score``) configured by
``script/config/simulation/metric_aggregator/closed_loop_{non,}reactive_agents_weighted_average.yaml``:

``score = prod(multiplier metrics) * sum_i(w_i * m_i) / sum_i(w_i)``

with multipliers ``no_ego_at_fault_collisions`` (1 / 0.5 / 0), ``drivable_area_compliance``,
``ego_is_making_progress``, ``driving_direction_compliance`` (1 / 0.5 / 0) and weights
``ego_progress_along_expert_route`` 5, ``time_to_collision_within_bound`` 5,
``speed_limit_compliance`` 4, ``ego_is_comfortable`` 2. Metrics without a score (the low-level
ones) take no part. Each metric is documented in its own module.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, Mapping, Tuple

import numpy as np

from betop_planner.history import SimulationHistory
from betop_planner.maps.bridges import bridged_map
from betop_planner.metrics.collisions import CollisionConfig, find_collisions
from betop_planner.metrics.comfort import ComfortConfig, ego_is_comfortable
from betop_planner.metrics.drivable_area import DrivableAreaConfig, drivable_area_compliance
from betop_planner.metrics.driving_direction import DrivingDirectionConfig, driving_direction_compliance
from betop_planner.metrics.progress import ProgressConfig, is_making_progress, progress_ratio
from betop_planner.metrics.route import map_queries
from betop_planner.metrics.samples import (
    MetricInputError,
    agent_samples,
    ego_samples,
    num_metric_samples,
)
from betop_planner.metrics.speed_limit import SpeedLimitConfig, speed_limit_compliance
from betop_planner.metrics.ttc import TTCConfig, time_to_collision, ttc_score

MULTIPLIER_METRICS: Tuple[str, ...] = (
    "no_ego_at_fault_collisions",
    "drivable_area_compliance",
    "ego_is_making_progress",
    "driving_direction_compliance",
)
WEIGHTED_METRICS: Dict[str, float] = {
    "ego_progress_along_expert_route": 5.0,
    "time_to_collision_within_bound": 5.0,
    "speed_limit_compliance": 4.0,
    "ego_is_comfortable": 2.0,
}
DEFAULT_WEIGHT = 1.0


@dataclass(frozen=True)
class ClosedLoopConfig:
    """Thresholds of every closed-loop metric (nuPlan's defaults)."""

    collision: CollisionConfig = field(default_factory=CollisionConfig)
    drivable_area: DrivableAreaConfig = field(default_factory=DrivableAreaConfig)
    driving_direction: DrivingDirectionConfig = field(default_factory=DrivingDirectionConfig)
    progress: ProgressConfig = field(default_factory=ProgressConfig)
    ttc: TTCConfig = field(default_factory=TTCConfig)
    speed_limit: SpeedLimitConfig = field(default_factory=SpeedLimitConfig)
    comfort: ComfortConfig = field(default_factory=ComfortConfig)


def weighted_score(
    metrics: Mapping[str, float],
    multipliers: Tuple[str, ...] = MULTIPLIER_METRICS,
    weights: Mapping[str, float] = WEIGHTED_METRICS,
    default_weight: float = DEFAULT_WEIGHT,
) -> float:
    """nuPlan's ``_compute_scenario_score``: product of multipliers times the weighted mean of the rest.

    :param metrics: metric name -> score; None values are skipped; a key named ``score`` is ignored.
    :param multipliers: names that multiply.
    :param weights: weights of the averaged metrics; others get ``default_weight``.
    :param default_weight: weight of unlisted metrics.
    :return: the scenario score (0 when nothing is averaged).
    """
    factor, total, wsum = 1.0, 0.0, 0.0
    for name, value in metrics.items():
        if name == "score" or value is None:
            continue
        if name in multipliers:
            factor *= float(value)
        else:
            w = float(weights.get(name, default_weight))
            total += w * float(value)
            wsum += w
    return factor * (total / wsum if wsum else 0.0)


def closed_loop_metrics(history: SimulationHistory, config: ClosedLoopConfig = ClosedLoopConfig()) -> Dict[str, float]:
    """Every closed-loop sub-score of one run (nuPlan's names) and ``score``.

    :param history: a closed-loop run.
    :param config: thresholds.
    :return: metric name -> value in [0, 1], plus ``score``.
    """
    dt = history.log.dt
    num = num_metric_samples(history)
    if history.ego.shape[0] < num:
        raise MetricInputError(f"scenario '{history.log.scenario_id}': ego holds {history.ego.shape[0]} states, {num} needed")
    ego = ego_samples(history.ego[:num], dt)
    agents = agent_samples(history.agents, num)
    queries = map_queries(history.log.map)

    center_xy = ego.center[:, :2]
    center_route = queries.driven_route(center_xy)
    corners_route = queries.corners_route(ego.corners)
    in_lanes = queries.in_common_or_connected(corners_route)

    collisions = find_collisions(ego, agents, in_lanes, config.collision)
    collision_sample = np.full(agents.ids.shape[0], np.iinfo(np.int64).max, dtype=np.int64)
    for c in collisions.collisions:
        collision_sample[c.agent] = c.sample
    ttc = time_to_collision(
        ego,
        agents,
        in_lanes,
        queries.in_intersection(ego.rear_axle[:, :2]),
        collision_sample,
        collisions.at_fault_samples,
        config.ttc,
    )
    # nuPlan compares against the whole expert trajectory of the scenario, however long the run was
    k = history.log.num_history
    expert = ego_samples(history.log.ego[k : k + history.log.num_iterations], dt)
    # progress runs on the lane graph as nuPlan sees it (bridge connectors cut in): its per-frame
    # accounting depends on where roadblocks end, the other metrics' results do not
    bridged = map_queries(bridged_map(history.log.map))
    ratio, _, _ = progress_ratio(bridged, center_xy, expert.center[:, :2], config.progress)

    out: Dict[str, float] = {
        "no_ego_at_fault_collisions": collisions.score,
        "drivable_area_compliance": drivable_area_compliance(queries, ego.corners, corners_route, center_route, config.drivable_area),
        "driving_direction_compliance": driving_direction_compliance(queries, center_xy, center_route, ego.timestamps_us, config.driving_direction),
        "ego_is_making_progress": is_making_progress(ratio, config.progress),
        "ego_progress_along_expert_route": ratio,
        "time_to_collision_within_bound": ttc_score(ttc, config.ttc),
        "speed_limit_compliance": speed_limit_compliance(queries, ego.speed, center_route, ego.timestamps_us, config.speed_limit),
        "ego_is_comfortable": ego_is_comfortable(ego.states, ego.timestamps_us, dt, config.comfort, history.log.ego[k - 1] if k > 0 else None),
    }
    out["score"] = weighted_score(out)
    return out
