"""Planner interface mirroring nuPlan's ``AbstractPlanner``, over the core's :class:`Scene`.

The same planner classes run in the built-in simulator and, through thin adapters in
``betop_planner.nuplan``, in nuPlan's own simulator.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass
from typing import Dict, Tuple

import numpy as np

from betop_planner.common.state import DT, NUM_FUTURE_STEPS, EgoIndex
from betop_planner.maps.map_model import RoadMap
from betop_planner.scene import Scene

MIN_PLAN_HORIZON_S = NUM_FUTURE_STEPS * DT  # a planner must cover 8 s


class TrajectoryError(ValueError):
    """A planner returned something the controller cannot track."""


@dataclass(frozen=True)
class Trajectory:
    """Ego states at a fixed step starting at the present.

    :param states: [T, EgoIndex.SIZE] rear-axle states; states[0] is at ``start_time_s``.
    :param start_time_s: [s] scenario time of states[0].
    :param dt: [s] step between states.
    """

    states: np.ndarray
    start_time_s: float
    dt: float = DT

    def __post_init__(self) -> None:
        object.__setattr__(self, "states", np.asarray(self.states, dtype=np.float64))

    @property
    def duration_s(self) -> float:
        """:return: [s] time covered after states[0]."""
        return (len(self.states) - 1) * self.dt

    @property
    def times_s(self) -> np.ndarray:
        """:return: [T] scenario time of each state."""
        return self.start_time_s + self.dt * np.arange(len(self.states))

    def validate(self, min_horizon_s: float = MIN_PLAN_HORIZON_S) -> None:
        """Raise :class:`TrajectoryError` naming what is wrong: shape, non-finite values, horizon.

        :param min_horizon_s: [s] minimum time covered.
        """
        s = self.states
        if s.ndim != 2 or s.shape[1] != EgoIndex.SIZE:
            raise TrajectoryError(f"trajectory states must be [T, {int(EgoIndex.SIZE)}], got {s.shape}")
        if len(s) < 2:
            raise TrajectoryError(f"trajectory has {len(s)} states; at least 2 are needed")
        bad = ~np.isfinite(s)
        if bad.any():
            rows = np.unique(np.nonzero(bad)[0])
            raise TrajectoryError(f"trajectory holds non-finite values at steps {rows[:5].tolist()}")
        if not (self.dt > 0 and np.isfinite(self.dt)):
            raise TrajectoryError(f"trajectory step must be positive, got {self.dt}")
        if self.duration_s + 1e-6 < min_horizon_s:
            raise TrajectoryError(f"trajectory covers {self.duration_s:.2f} s; at least {min_horizon_s:.1f} s needed")

    def state_at(self, time_s: float) -> np.ndarray:
        """Linear interpolation of the state at a scenario time (headings interpolated on the circle).

        :param time_s: [s] scenario time within the trajectory.
        :return: [EgoIndex.SIZE] state.
        """
        u = (time_s - self.start_time_s) / self.dt
        u = float(np.clip(u, 0.0, len(self.states) - 1))
        i = min(int(np.floor(u)), len(self.states) - 2)
        w = u - i
        a, b = self.states[i], self.states[i + 1]
        out = a * (1.0 - w) + b * w
        dh = np.arctan2(np.sin(b[EgoIndex.HEADING] - a[EgoIndex.HEADING]), np.cos(b[EgoIndex.HEADING] - a[EgoIndex.HEADING]))
        out[EgoIndex.HEADING] = a[EgoIndex.HEADING] + w * dh
        return out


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
