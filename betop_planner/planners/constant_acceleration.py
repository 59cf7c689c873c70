"""Constant-acceleration planner: the motion model the BeTop paper mines Test14-Inter against ("CAV").

Drives straight on along the present heading, keeping the present longitudinal acceleration;
a decelerating ego stops at standstill and stays there (speeds are clipped at 0, never reversed).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, Optional

import numpy as np

from betop_planner.common.state import DT, NUM_FUTURE_STEPS, EgoIndex
from betop_planner.planners.baselines import (
    FALLBACK_DECEL,
    PlannerConfigError,
    StepTimer,
    _finite_speed,
    braking_speeds,
    straight_line_trajectory,
)
from betop_planner.planners.fallback import FallbackGuard
from betop_planner.planners.interface import AbstractPlanner, PlannerInitialization, PlannerInput
from betop_planner.trajectory import Trajectory


@dataclass(frozen=True)
class ConstantAccelerationConfig:
    """Configuration of :class:`ConstantAccelerationPlanner`.

    :param horizon_s: [s] planned horizon.
    :param dt: [s] step of the planned states.
    :param max_speed: [m/s] speeds are also capped here (an accelerating ego would otherwise grow without bound).
    """

    horizon_s: float = NUM_FUTURE_STEPS * DT
    dt: float = DT
    max_speed: float = 40.0

    def __post_init__(self) -> None:
        if not (np.isfinite(self.dt) and self.dt > 0):
            raise PlannerConfigError(f"dt must be positive, got {self.dt}")
        if not (np.isfinite(self.horizon_s) and self.horizon_s >= self.dt):
            raise PlannerConfigError(f"horizon_s must be at least one step (dt={self.dt}), got {self.horizon_s}")
        if not (np.isfinite(self.max_speed) and self.max_speed > 0):
            raise PlannerConfigError(f"max_speed must be positive, got {self.max_speed}")

    @property
    def num_steps(self) -> int:
        """:return: steps after the present."""
        return int(round(self.horizon_s / self.dt))


def constant_acceleration_speeds(speed: float, acceleration: float, num_steps: int, dt: float, max_speed: float) -> np.ndarray:
    """:param speed: [m/s] present speed. :param acceleration: [m/s^2] kept constant.
    :param num_steps: steps after the present. :param dt: [s]. :param max_speed: [m/s] cap.
    :return: [num_steps + 1] speeds clipped to [0, max_speed] (the first one is the present speed)."""
    speeds = float(speed) + float(acceleration) * dt * np.arange(num_steps + 1)
    speeds = np.clip(speeds, 0.0, max(max_speed, float(speed)))
    speeds[0] = speed
    return speeds


class ConstantAccelerationPlanner(AbstractPlanner):
    """Straight on at the present longitudinal acceleration, stopping at standstill.

    :param config: horizon, step and speed cap.
    """

    def __init__(self, config: Optional[ConstantAccelerationConfig] = None) -> None:
        self._config = config or ConstantAccelerationConfig()
        self._timer = StepTimer()
        self._guard = FallbackGuard()

    def name(self) -> str:
        """:return: planner name."""
        return "constant_acceleration"

    def initialize(self, initialization: PlannerInitialization) -> None:
        """Nothing to prepare; resets the timing and fallback statistics. :param initialization: unused."""
        self._timer.reset()
        self._guard.reset()

    def compute_planner_trajectory(self, current_input: PlannerInput) -> Trajectory:
        """:param current_input: the scene. :return: the straight constant-acceleration trajectory (checked by the guard)."""
        self._timer.start()
        scene = current_input.scene
        ego = scene.ego_state
        cfg = self._config

        def plan() -> Trajectory:
            speeds = constant_acceleration_speeds(float(ego[EgoIndex.VX]), float(ego[EgoIndex.AX]), cfg.num_steps, cfg.dt, cfg.max_speed)
            return straight_line_trajectory(ego, speeds, scene.time_s, cfg.dt)

        def brake() -> Trajectory:
            return straight_line_trajectory(ego, braking_speeds(_finite_speed(scene), FALLBACK_DECEL, cfg.num_steps, cfg.dt), scene.time_s, cfg.dt)

        try:
            return self._guard.run(current_input.iteration, plan, brake, scene)
        finally:
            self._timer.stop()

    def generate_planner_report(self) -> Dict[str, object]:
        """:return: step count, compute time statistics and fallbacks."""
        return {**self._timer.report(), **self._guard.report()}
