"""Kinematic bicycle motion model about the rear axle, batched (nuPlan's ``KinematicBicycleModel``).

The model takes the tracker's ideal commands (longitudinal acceleration, steering rate), passes
them through nuPlan's first-order actuator delays, and advances the state by one explicit
(forward) Euler step. Every state in the batch advances by the same ``dt``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple, Optional

import numpy as np

from betop_planner.common.geometry import wrap_angle
from betop_planner.common.state import EgoIndex
from betop_planner.common.vehicle import PACIFICA, VehicleParameters


class CommandIndex:
    """Last axis of a command array ``[..., CommandIndex.SIZE]`` (what the tracker hands the model)."""

    ACCELERATION = 0  # [m/s^2] ideal longitudinal acceleration at the rear axle
    STEERING_RATE = 1  # [rad/s] ideal front-tyre steering rate
    SIZE = 2


@dataclass(frozen=True)
class BicycleParameters:
    """Actuator limits and delays of the motion model (nuPlan's ``KinematicBicycleModel`` defaults).

    :param accel_time_constant: [s] time constant of the first-order lag on acceleration.
    :param steering_angle_time_constant: [s] time constant of the first-order lag on steering angle.
    :param max_steering_angle: [rad] bound on the absolute front-tyre steering angle.
    """

    accel_time_constant: float = 0.2
    steering_angle_time_constant: float = 0.05
    max_steering_angle: float = np.pi / 3.0

    def __post_init__(self) -> None:
        for name in ("accel_time_constant", "steering_angle_time_constant"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0.0):
                raise ValueError(f"BicycleParameters.{name} must be finite and >= 0, got {value}")
        if not (np.isfinite(self.max_steering_angle) and 0.0 < self.max_steering_angle < np.pi / 2.0):
            raise ValueError(f"BicycleParameters.max_steering_angle must lie in (0, pi/2), got {self.max_steering_angle}")


def _check_batch(states: np.ndarray, commands: np.ndarray, dt: float) -> None:
    if states.ndim != 2 or states.shape[1] != EgoIndex.SIZE:
        raise ValueError(f"states must be [B, {int(EgoIndex.SIZE)}], got {states.shape}")
    if commands.shape != (states.shape[0], CommandIndex.SIZE):
        raise ValueError(f"commands must be [B={states.shape[0]}, {CommandIndex.SIZE}], got {commands.shape}")
    if not np.isfinite(states).all():
        rows = np.unique(np.nonzero(~np.isfinite(states))[0])
        raise ValueError(f"states hold non-finite values in rows {rows[:5].tolist()}")
    if not np.isfinite(commands).all():
        rows = np.unique(np.nonzero(~np.isfinite(commands))[0])
        raise ValueError(f"commands hold non-finite values in rows {rows[:5].tolist()}")
    if not (np.isfinite(dt) and dt > 0.0):
        raise ValueError(f"dt must be a positive number of seconds, got {dt}")


class BicycleState(NamedTuple):
    """The columns of a batch of ego states the bicycle model evolves, each [B].

    Kept as separate arrays inside closed-loop loops, where assembling a [B, 9] array every
    step would cost more than the step itself. Inside such loops the heading is continuous (not
    wrapped); :meth:`write` wraps it, as nuPlan does after every step.
    """

    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    velocity: np.ndarray  # body-frame longitudinal speed at the rear axle
    acceleration: np.ndarray  # realised longitudinal acceleration (the lagged actuator state)
    steering: np.ndarray
    steering_rate: np.ndarray

    @staticmethod
    def from_array(states: np.ndarray) -> "BicycleState":
        """:param states: [B, EgoIndex.SIZE] states. :return: their columns (views)."""
        return BicycleState(
            states[:, EgoIndex.X],
            states[:, EgoIndex.Y],
            states[:, EgoIndex.HEADING],
            states[:, EgoIndex.VX],
            states[:, EgoIndex.AX],
            states[:, EgoIndex.STEERING],
            states[:, EgoIndex.STEERING_RATE],
        )

    def write(self, out: np.ndarray) -> None:
        """Fill ``out`` [..., EgoIndex.SIZE] (columns shaped [...]), headings wrapped to [-pi, pi).

        Lateral velocity and acceleration are zero in this model.

        :param out: destination array.
        """
        out[..., EgoIndex.X] = self.x
        out[..., EgoIndex.Y] = self.y
        out[..., EgoIndex.HEADING] = wrap_angle(self.heading)
        out[..., EgoIndex.VX] = self.velocity
        out[..., EgoIndex.VY] = 0.0
        out[..., EgoIndex.AX] = self.acceleration
        out[..., EgoIndex.AY] = 0.0
        out[..., EgoIndex.STEERING] = self.steering
        out[..., EgoIndex.STEERING_RATE] = self.steering_rate


def bicycle_step(
    state: BicycleState,
    acceleration_command: np.ndarray,
    steering_rate_command: np.ndarray,
    dt: float,
    wheel_base: float,
    params: BicycleParameters,
    out: Optional[BicycleState] = None,
) -> BicycleState:
    """One unchecked step of the model on state columns (the core of :func:`propagate_bicycle`).

    :param state: current columns, each [B].
    :param acceleration_command: [B] ideal longitudinal acceleration.
    :param steering_rate_command: [B] ideal steering rate.
    :param dt: [s] step.
    :param wheel_base: [m] wheel base.
    :param params: actuator delays and steering limit.
    :param out: columns to write the result into (must not share memory with ``state``); new
        arrays when None. Closed-loop loops pass views of their output buffer.
    :return: columns after ``dt`` (``out`` when given).
    """
    if out is None:
        out = BicycleState(*(np.empty_like(state.x) for _ in BicycleState._fields))
    # First-order lags (backward-Euler discretisation, as nuPlan): acceleration moves a fraction
    # dt / (dt + tau) towards the command. For steering the lag acts on the angle the ideal rate
    # would reach after dt, so the realised rate is that same fraction of the commanded rate.
    accel_gain = dt / (dt + params.accel_time_constant)
    steering_gain = dt / (dt + params.steering_angle_time_constant)
    np.add(state.acceleration, accel_gain * (acceleration_command - state.acceleration), out=out.acceleration)
    np.multiply(steering_gain, steering_rate_command, out=out.steering_rate)

    # Forward Euler from the current state: the pose moves with the current speed and steering.
    travel = dt * state.velocity
    np.add(state.x, travel * np.cos(state.heading), out=out.x)
    np.add(state.y, travel * np.sin(state.heading), out=out.y)
    np.add(state.heading, travel * np.tan(state.steering) / wheel_base, out=out.heading)  # wrapped on write
    np.add(state.velocity, dt * out.acceleration, out=out.velocity)
    # the recorded steering rate is the one before the angle is clipped, as in nuPlan
    limit = params.max_steering_angle
    np.minimum(np.maximum(state.steering + dt * out.steering_rate, -limit), limit, out=out.steering)
    return out


def propagate_bicycle(
    states: np.ndarray,
    commands: np.ndarray,
    dt: float,
    vehicle: VehicleParameters = PACIFICA,
    params: BicycleParameters = BicycleParameters(),
) -> np.ndarray:
    """Advance a batch of ego states by one step of the kinematic bicycle model.

    :param states: [B, EgoIndex.SIZE] rear-axle states; AX and STEERING are the actuator states
        the delays start from.
    :param commands: [B, 2] ideal (longitudinal acceleration [m/s^2], steering rate [rad/s]).
    :param dt: [s] step length.
    :param vehicle: vehicle geometry (wheel base).
    :param params: actuator delays and steering limit.
    :return: [B, EgoIndex.SIZE] states after ``dt``.
    """
    states = np.asarray(states, dtype=np.float64)
    commands = np.asarray(commands, dtype=np.float64)
    _check_batch(states, commands, dt)
    state = bicycle_step(
        BicycleState.from_array(states),
        commands[:, CommandIndex.ACCELERATION],
        commands[:, CommandIndex.STEERING_RATE],
        float(dt),
        vehicle.wheel_base,
        params,
    )
    out = np.empty_like(states)
    state.write(out)
    return out
