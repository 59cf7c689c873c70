"""Baseline planners that anchor the scores: log replay (the expert oracle) and constant velocity.

Also holds the two small mechanisms every baseline shares: :class:`StepTimer` (the compute-time
part of ``generate_planner_report``) and :func:`straight_line_trajectory` (a timed speed profile
along the present heading, used by constant velocity and by the IDM planner's braking fallback).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Dict, List, Optional

import numpy as np

from betop_planner.common.kinematics import ego_states_from_poses
from betop_planner.common.state import DT, NUM_FUTURE_STEPS, EgoIndex
from betop_planner.planners.fallback import FallbackGuard
from betop_planner.planners.interface import AbstractPlanner, PlannerInitialization, PlannerInput
from betop_planner.scene import ScenarioLog, Scene
from betop_planner.trajectory import Trajectory

MS_PER_S = 1000.0


class PlannerConfigError(ValueError):
    """A planner was configured with a bad value (the message names the field)."""


class StepTimer:
    """Wall-time statistics of a planner's steps (the shared part of ``generate_planner_report``)."""

    def __init__(self) -> None:
        """Start with no recorded steps."""
        self._durations_s: List[float] = []
        self._start: Optional[float] = None

    def reset(self) -> None:
        """Forget all recorded steps (called from ``initialize``)."""
        self._durations_s = []
        self._start = None

    def start(self) -> None:
        """Mark the beginning of a step."""
        self._start = time.perf_counter()

    def stop(self) -> None:
        """Mark the end of the step started last; a stop without a start is ignored."""
        if self._start is not None:
            self._durations_s.append(time.perf_counter() - self._start)
            self._start = None

    @property
    def durations_s(self) -> np.ndarray:
        """:return: [S] wall time of each recorded step [s]."""
        return np.asarray(self._durations_s, dtype=np.float64)

    def report(self) -> Dict[str, object]:
        """:return: step count and mean / p95 / max compute time in milliseconds (NaN before any step)."""
        d = self.durations_s * MS_PER_S
        if len(d) == 0:
            return {"num_steps": 0, "mean_compute_ms": float("nan"), "p95_compute_ms": float("nan"), "max_compute_ms": float("nan")}
        return {
            "num_steps": int(len(d)),
            "mean_compute_ms": float(d.mean()),
            "p95_compute_ms": float(np.percentile(d, 95)),
            "max_compute_ms": float(d.max()),
        }


def straight_line_trajectory(ego_state: np.ndarray, speeds: np.ndarray, start_time_s: float, dt: float = DT) -> Trajectory:
    """A trajectory along the present heading with a given speed profile.

    Distances integrate the speeds with the trapezoid rule, so a profile decelerating to zero stops
    where the constant-deceleration kinematics say it should.

    :param ego_state: [EgoIndex.SIZE] present ego state (rear axle); it becomes states[0].
    :param speeds: [T] longitudinal speed at each output step, speeds[0] at the present.
    :param start_time_s: [s] scenario time of the present.
    :param dt: [s] step.
    :return: trajectory of T states.
    """
    ego_state = np.asarray(ego_state, dtype=np.float64)
    speeds = np.asarray(speeds, dtype=np.float64)
    if speeds.ndim != 1 or len(speeds) < 2:
        raise ValueError(f"speeds must be a [T>=2] profile, got shape {speeds.shape}")
    dist = np.concatenate([[0.0], np.cumsum(0.5 * (speeds[1:] + speeds[:-1]) * dt)])  # [T]
    heading = ego_state[EgoIndex.HEADING]
    poses = np.empty((len(speeds), 3))
    poses[:, 0] = ego_state[EgoIndex.X] + dist * np.cos(heading)
    poses[:, 1] = ego_state[EgoIndex.Y] + dist * np.sin(heading)
    poses[:, 2] = heading
    states = ego_states_from_poses(poses, dt)
    states[0] = ego_state
    return Trajectory(states, start_time_s, dt)


def braking_speeds(speed: float, decel: float, num_steps: int = NUM_FUTURE_STEPS, dt: float = DT) -> np.ndarray:
    """Speed profile of a constant deceleration to standstill.

    :param speed: [m/s] present speed (negative values are treated as standing).
    :param decel: [m/s^2] deceleration, positive.
    :param num_steps: steps after the present.
    :param dt: [s] step.
    :return: [num_steps + 1] speeds, the first being the present speed.
    """
    if not decel > 0:
        raise PlannerConfigError(f"braking deceleration must be positive, got {decel}")
    return np.maximum(max(float(speed), 0.0) - decel * dt * np.arange(num_steps + 1), 0.0)


@dataclass(frozen=True)
class ConstantVelocityConfig:
    """Configuration of :class:`ConstantVelocityPlanner`.

    :param horizon_s: [s] planned horizon.
    :param dt: [s] step of the planned states.
    """

    horizon_s: float = NUM_FUTURE_STEPS * DT
    dt: float = DT

    def __post_init__(self) -> None:
        if not (self.dt > 0 and np.isfinite(self.dt)):
            raise PlannerConfigError(f"dt must be positive, got {self.dt}")
        if not (self.horizon_s >= self.dt and np.isfinite(self.horizon_s)):
            raise PlannerConfigError(f"horizon_s must be at least one step (dt={self.dt}), got {self.horizon_s}")

    @property
    def num_steps(self) -> int:
        """:return: steps after the present."""
        return int(round(self.horizon_s / self.dt))


class ConstantVelocityPlanner(AbstractPlanner):
    """Drives straight on along the present heading at the present longitudinal speed.

    :param config: horizon and step.
    """

    def __init__(self, config: Optional[ConstantVelocityConfig] = None) -> None:
        self._config = config or ConstantVelocityConfig()
        self._timer = StepTimer()
        self._guard = FallbackGuard()

    def name(self) -> str:
        """:return: planner name."""
        return "constant_velocity"

    def initialize(self, initialization: PlannerInitialization) -> None:
        """Nothing to prepare; resets the timing and fallback statistics. :param initialization: unused."""
        self._timer.reset()
        self._guard.reset()

    def compute_planner_trajectory(self, current_input: PlannerInput) -> Trajectory:
        """:param current_input: the scene. :return: the straight constant-speed trajectory (checked by the guard)."""
        self._timer.start()
        scene = current_input.scene
        cfg = self._config

        def plan() -> Trajectory:
            speeds = np.full(cfg.num_steps + 1, float(scene.ego_state[EgoIndex.VX]))
            return straight_line_trajectory(scene.ego_state, speeds, scene.time_s, cfg.dt)

        def brake() -> Trajectory:
            speeds = braking_speeds(_finite_speed(scene), FALLBACK_DECEL, cfg.num_steps, cfg.dt)
            return straight_line_trajectory(scene.ego_state, speeds, scene.time_s, cfg.dt)

        try:
            return self._guard.run(current_input.iteration, plan, brake, scene)
        finally:
            self._timer.stop()

    def generate_planner_report(self) -> Dict[str, object]:
        """:return: step count, compute time statistics and fallbacks."""
        return {**self._timer.report(), **self._guard.report()}


#: [m/s^2] brake of a baseline whose plan the guard refused (nuPlan's comfort bound on deceleration)
FALLBACK_DECEL = 4.05


def _finite_speed(scene: "Scene") -> float:
    """:return: [m/s] ego's present longitudinal speed, 0 when it is not finite (the brake must be finite)."""
    speed = float(scene.ego_state[EgoIndex.VX])
    return speed if np.isfinite(speed) else 0.0


@dataclass(frozen=True)
class LogReplayConfig:
    """Configuration of :class:`LogReplayPlanner`.

    :param num_future_steps: expert steps returned after the present one.
    """

    num_future_steps: int = NUM_FUTURE_STEPS

    def __post_init__(self) -> None:
        if int(self.num_future_steps) != self.num_future_steps or self.num_future_steps < 1:
            raise PlannerConfigError(f"num_future_steps must be a positive integer, got {self.num_future_steps}")


class LogReplayPlanner(AbstractPlanner):
    """The expert oracle (nuPlan's ``LogFuturePlanner``): returns the log's ego states from the present iteration.

    The returned states[0] is the *log's* ego state at the iteration (as nuPlan does), so in closed
    loop the controller tracks the expert path from wherever ego is. A log shorter than the horizon
    is extended by holding the last logged speed along the last logged heading (counted in the report).

    :param config: horizon.
    """

    requires_scenario = True

    def __init__(self, config: Optional[LogReplayConfig] = None) -> None:
        self._config = config or LogReplayConfig()
        self._log: Optional[ScenarioLog] = None
        self._timer = StepTimer()
        self._num_padded_steps = 0

    def name(self) -> str:
        """:return: planner name."""
        return "log_replay"

    def initialize_with_log(self, log: ScenarioLog) -> None:
        """Give the planner the scenario it replays; the simulator calls this before :meth:`initialize`.

        :param log: the scenario log.
        """
        if not isinstance(log, ScenarioLog):
            raise TypeError(f"log replay needs a ScenarioLog, got {type(log).__name__}")
        self._log = log

    def initialize(self, initialization: PlannerInitialization) -> None:
        """Check a log was given (and is the same scenario, when ids are set). :param initialization: map, route, goal."""
        if self._log is None:
            raise RuntimeError("LogReplayPlanner.initialize_with_log(log) must be called before initialize()")
        if initialization.scenario_id and initialization.scenario_id != self._log.scenario_id:
            raise ValueError(f"log replay holds scenario '{self._log.scenario_id}' but was initialised for '{initialization.scenario_id}'")
        self._timer.reset()
        self._num_padded_steps = 0

    def compute_planner_trajectory(self, current_input: PlannerInput) -> Trajectory:
        """:param current_input: the scene (its iteration picks the log step). :return: the expert's states."""
        if self._log is None:
            raise RuntimeError("LogReplayPlanner has no log: call initialize_with_log(log) first")
        self._timer.start()
        log = self._log
        k = log.step_index(current_input.iteration)
        n = self._config.num_future_steps
        states = log.ego[k : k + n + 1]  # [<=n+1, 9] present + future
        missing = n + 1 - len(states)
        if missing > 0:
            last = states[-1]
            tail = straight_line_trajectory(last, np.full(missing + 1, last[EgoIndex.VX]), 0.0, log.dt).states
            states = np.concatenate([states, tail[1:]])
            self._num_padded_steps += missing
        trajectory = Trajectory(states.copy(), current_input.scene.time_s, log.dt)
        self._timer.stop()
        return trajectory

    def generate_planner_report(self) -> Dict[str, object]:
        """:return: step count, compute time statistics, and steps padded past the log's end."""
        report = self._timer.report()
        report["num_padded_steps"] = self._num_padded_steps
        return report
