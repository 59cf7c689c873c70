"""The plan every planner returns and every controller tracks: ego states at a fixed step.

A contract shared by every layer (controllers, planners, simulation, metrics), so it lives beside
:mod:`betop_planner.scene` rather than with the planners.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from betop_planner.common.state import DT, NUM_FUTURE_STEPS, EgoIndex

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
