"""Planner step timing shared by the planner benchmarks (``bench_pdm.py``, ``bench_betop_planner.py``)."""

from __future__ import annotations

import time
from typing import Iterable, List

import numpy as np

from betop_planner.planners.interface import AbstractPlanner, PlannerInitialization, PlannerInput
from betop_planner.scene import ScenarioLog


def planner_step_times_ms(planner: AbstractPlanner, logs: Iterable[ScenarioLog], every: int) -> np.ndarray:
    """Open-loop step latency: each log's scenes replayed to the planner, every n-th iteration.

    :param planner: the planner (initialised here once per log).
    :param logs: scenario logs.
    :param every: plan every n-th iteration.
    :return: [N] wall time of each ``compute_planner_trajectory`` call [ms].
    """
    times: List[float] = []
    for log in logs:
        planner.initialize(PlannerInitialization(log.map, log.route_roadblock_ids, log.mission_goal, log.scenario_id))
        for it in range(0, log.num_iterations - 1, every):
            scene = log.scene_at(it)
            start = time.perf_counter()
            planner.compute_planner_trajectory(PlannerInput(it, scene))
            times.append(time.perf_counter() - start)
    return np.asarray(times) * 1e3
