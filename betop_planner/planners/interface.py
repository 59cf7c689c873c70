"""Planner interface mirroring nuPlan's ``AbstractPlanner``, over the core's :class:`Scene`.

The same planner classes run in the built-in simulator and, through thin adapters in
``betop_planner.nuplan``, in nuPlan's own simulator.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass
from typing import Dict, Tuple

import numpy as np

from betop_planner.maps.map_model import RoadMap
from betop_planner.scene import Scene
from betop_planner.trajectory import MIN_PLAN_HORIZON_S, Trajectory, TrajectoryError

# Trajectory is re-exported: it is what compute_planner_trajectory returns.
__all__ = [
    "MIN_PLAN_HORIZON_S",
    "AbstractPlanner",
    "PlannerInitialization",
    "PlannerInput",
    "Trajectory",
    "TrajectoryError",
]


@dataclass(frozen=True)
class PlannerInitialization:
    """What a planner gets once per scenario (nuPlan's ``PlannerInitialization``).

    :param map: the road map.
    :param route_roadblock_ids: ego's route.
    :param mission_goal: [3] goal pose.
    :param scenario_id: scenario name (for reports only; planners must not look up the log).
    """

    map: RoadMap
    route_roadblock_ids: Tuple[str, ...]
    mission_goal: np.ndarray
    scenario_id: str = ""


@dataclass(frozen=True)
class PlannerInput:
    """What a planner gets each step (nuPlan's ``PlannerInput``): the scene holds the 2 s buffer.

    :param iteration: simulation iteration index.
    :param scene: history buffer, present traffic lights, map and route.
    """

    iteration: int
    scene: Scene


class AbstractPlanner(abc.ABC):
    """Base class of every planner; subclasses set ``requires_scenario`` only for log replay."""

    #: True only for oracle planners (log replay) that read the scenario log; the simulator then
    #: passes the log to :meth:`initialize_with_log`.
    requires_scenario: bool = False

    @abc.abstractmethod
    def name(self) -> str:
        """:return: planner name."""

    @abc.abstractmethod
    def initialize(self, initialization: PlannerInitialization) -> None:
        """Called once before the first step of a scenario. :param initialization: map, route, goal."""

    @abc.abstractmethod
    def compute_planner_trajectory(self, current_input: PlannerInput) -> Trajectory:
        """:param current_input: the scene at this step. :return: at least 8 s of states at 0.1 s."""

    def generate_planner_report(self) -> Dict[str, object]:
        """:return: timings and diagnostics gathered since initialize (planner-specific)."""
        return {}
