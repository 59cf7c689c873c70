"""Batched Intelligent Driver Model (Treiber et al.), as nuPlan's ``IDMPolicy`` defines it.

One implementation serves the expert driver, reactive agents, the IDM planner and PDM proposals.
All arguments broadcast against each other, so any batch of agents or proposals is one call.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

ACCELERATION_EXPONENT = 4.0


@dataclass(frozen=True)
class IDMParameters:
    """IDM parameters (nuPlan's defaults for its IDM agents).

    :param target_velocity: [m/s] desired speed in free traffic.
    :param min_gap: [m] minimum bumper-to-bumper gap to the leader.
    :param headway_time: [s] desired time headway.
    :param accel_max: [m/s^2] maximum acceleration.
    :param decel_max: [m/s^2] comfortable deceleration (positive).
    """

    target_velocity: float = 10.0
    min_gap: float = 1.0
    headway_time: float = 1.5
    accel_max: float = 1.0
    decel_max: float = 2.0


def idm_acceleration(
    velocity: float | np.ndarray,
    gap: float | np.ndarray,
    lead_velocity: float | np.ndarray,
    target_velocity: float | np.ndarray,
    min_gap: float | np.ndarray = 1.0,
    headway_time: float | np.ndarray = 1.5,
    accel_max: float | np.ndarray = 1.0,
    decel_max: float | np.ndarray = 2.0,
    exponent: float = ACCELERATION_EXPONENT,
) -> np.ndarray:
    """IDM acceleration, clipped to [-decel_max, accel_max] as nuPlan's forward-Euler solver does.

    :param velocity: [...] own speed [m/s].
    :param gap: [...] bumper-to-bumper distance to the leader [m]; ``np.inf`` for free road.
    :param lead_velocity: [...] leader speed along our path [m/s] (ignored where gap is inf).
    :param target_velocity: [...] desired speed [m/s], > 0.
    :param min_gap: [...] minimum gap [m].
    :param headway_time: [...] time headway [s].
    :param accel_max: [...] max acceleration [m/s^2].
    :param decel_max: [...] comfortable deceleration [m/s^2].
    :param exponent: acceleration exponent (nuPlan's IDM 4; tuplan_garage's PDM proposals 10).
    :return: [...] acceleration [m/s^2].
    """
    v = np.asarray(velocity, dtype=np.float64)
    target = np.maximum(np.asarray(target_velocity, dtype=np.float64), 1e-3)
    gap = np.asarray(gap, dtype=np.float64)
    lead_v = np.where(np.isfinite(gap), np.asarray(lead_velocity, dtype=np.float64), v)
    min_gap = np.asarray(min_gap, dtype=np.float64)
    s_star = min_gap + v * headway_time + v * (v - lead_v) / (2.0 * np.sqrt(accel_max * decel_max))
    # nuPlan clamps the gap at the minimum gap to avoid a division by zero
    s_alpha = np.maximum(gap, min_gap)
    interaction = np.where(np.isfinite(gap), (s_star / s_alpha) ** 2, 0.0)
    acc = accel_max * (1.0 - (v / target) ** exponent - interaction)
    return np.clip(acc, -np.asarray(decel_max), np.asarray(accel_max))


def idm_step(
    progress: np.ndarray,
    velocity: np.ndarray,
    acceleration: np.ndarray,
    dt: float,
) -> tuple:
    """Forward-Euler step of the longitudinal state, speeds kept non-negative.

    :param progress: [...] station along the path [m].
    :param velocity: [...] speed [m/s].
    :param acceleration: [...] acceleration from :func:`idm_acceleration`.
    :param dt: [s] step.
    :return: (progress, velocity) after dt.
    """
    new_v = np.maximum(np.asarray(velocity) + dt * np.asarray(acceleration), 0.0)
    return np.asarray(progress) + dt * np.asarray(velocity), new_v
