"""``ego_is_comfortable``: nuPlan's six comfort bounds on Savitzky-Golay filtered signals.

Sources: ``nuplan/planning/metrics/evaluation_metrics/common/ego_is_comfortable.py`` and the six
metrics it reads (``ego_lon_acceleration.py``, ``ego_lat_acceleration.py``, ``ego_jerk.py``,
``ego_lon_jerk.py``, ``ego_yaw_acceleration.py``, ``ego_yaw_rate.py``),
``evaluation_metrics/base/within_bound_metric_base.py`` (strict bounds: ``lo < v < hi`` at every
sample), ``utils/state_extractors.py`` (``extract_ego_acceleration``, ``extract_ego_jerk``,
``extract_ego_yaw_rate``, ``approximate_derivatives``, ``phase_unwrap``) and the bounds in
``script/config/common/simulation_metric/low_level/*.yaml``.

Signals (S samples, ``savgol`` = ``scipy.signal.savgol_filter``, mode ``interp``, rounded to 8 decimals):

- lon / lat acceleration: ``savgol(centre acceleration x / y, window min(8, S), order 2)``;
- jerk magnitude: derivative (window min(15, S), order 2) of ``savgol(|rear-axle acceleration|, 8, 2)``;
- lon jerk: the same derivative of the filtered centre longitudinal acceleration;
- yaw rate / yaw acceleration: first / second derivative of the phase-unwrapped rear-axle
  heading, window 5 (nuPlan never passes its window argument through), order 2 / 3.

Bounds: lon acceleration (-4.05, 2.40), |lat acceleration| < 4.89, |jerk| < 8.37,
|lon jerk| < 4.13, |yaw acceleration| < 1.93, |yaw rate| < 0.95.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, Optional

import numpy as np
from scipy.signal import savgol_filter

from betop_planner.common.state import EgoIndex
from betop_planner.common.vehicle import PACIFICA, VehicleParameters
from betop_planner.metrics.samples import MICROSECONDS_PER_SECOND, center_acceleration

DECIMALS = 8
ACCEL_WINDOW, ACCEL_ORDER = 8, 2
JERK_WINDOW, JERK_ORDER = 15, 2
YAW_WINDOW = 5
YAW_RATE_ORDER, YAW_ACCEL_ORDER = 2, 3


@dataclass(frozen=True)
class ComfortConfig:
    """nuPlan's comfort bounds (open intervals).

    :param min_lon_accel: [m/s^2]. :param max_lon_accel: [m/s^2]. :param max_abs_lat_accel: [m/s^2].
    :param max_abs_mag_jerk: [m/s^3]. :param max_abs_lon_jerk: [m/s^3].
    :param max_abs_yaw_accel: [rad/s^2]. :param max_abs_yaw_rate: [rad/s].
    """

    min_lon_accel: float = -4.05
    max_lon_accel: float = 2.40
    max_abs_lat_accel: float = 4.89
    max_abs_mag_jerk: float = 8.37
    max_abs_lon_jerk: float = 4.13
    max_abs_yaw_accel: float = 1.93
    max_abs_yaw_rate: float = 0.95


def _derivative(y: np.ndarray, t_s: np.ndarray, window: int, order: int, deriv: int) -> np.ndarray:
    # approximate_derivatives: window clipped to the sample count, step = mean spacing
    window = min(window, len(t_s))
    if not order < window:
        raise ValueError(f"comfort signals need more than {order} samples, got {len(t_s)}")
    dx = np.diff(t_s)
    if not (dx > 0).all():
        raise ValueError("sample times must increase strictly")
    return savgol_filter(y, polyorder=order, window_length=window, deriv=deriv, delta=float(dx.mean()))


def _phase_unwrap(headings: np.ndarray) -> np.ndarray:
    adjustments = np.zeros_like(headings)
    adjustments[1:] = np.cumsum(np.round(np.diff(headings) / (2.0 * np.pi)))
    return headings - 2.0 * np.pi * adjustments


def comfort_signals(
    states: np.ndarray,
    timestamps_us: np.ndarray,
    dt: float,
    vehicle: VehicleParameters = PACIFICA,
    previous_state: Optional[np.ndarray] = None,
) -> Dict[str, np.ndarray]:
    """The six filtered signals nuPlan bounds.

    :param states: [S, EgoIndex.SIZE] rear-axle states.
    :param timestamps_us: [S] sample times.
    :param dt: [s] step (for the yaw acceleration of the centre shift).
    :param vehicle: ego geometry.
    :param previous_state: the state before the first sample, for its yaw acceleration (see
        :func:`~betop_planner.metrics.samples.ego_yaw_rate_and_accel`).
    :return: name -> [S] signal (nuPlan's metric names).
    """
    states = np.asarray(states, dtype=np.float64)
    t_s = np.asarray(timestamps_us, dtype=np.float64) / MICROSECONDS_PER_SECOND
    n = len(states)
    acc_c = center_acceleration(states, dt, vehicle, previous_state)  # [S, 2]
    acc_mag = np.hypot(states[:, EgoIndex.AX], states[:, EgoIndex.AY])

    def smooth(x: np.ndarray) -> np.ndarray:
        return np.round(savgol_filter(x, polyorder=ACCEL_ORDER, window_length=min(ACCEL_WINDOW, n)), DECIMALS)

    lon, lat, mag = smooth(acc_c[:, 0]), smooth(acc_c[:, 1]), smooth(acc_mag)
    heading = _phase_unwrap(states[:, EgoIndex.HEADING])
    return {
        "ego_lon_acceleration": lon,
        "ego_lat_acceleration": lat,
        "ego_jerk": np.round(_derivative(mag, t_s, JERK_WINDOW, JERK_ORDER, 1), DECIMALS),
        "ego_lon_jerk": np.round(_derivative(lon, t_s, JERK_WINDOW, JERK_ORDER, 1), DECIMALS),
        "ego_yaw_rate": np.round(_derivative(heading, t_s, YAW_WINDOW, YAW_RATE_ORDER, 1), DECIMALS),
        "ego_yaw_acceleration": np.round(_derivative(heading, t_s, YAW_WINDOW, YAW_ACCEL_ORDER, 2), DECIMALS),
    }


def comfort_within_bounds(signals: Dict[str, np.ndarray], config: ComfortConfig = ComfortConfig()) -> Dict[str, bool]:
    """:param signals: output of :func:`comfort_signals`. :param config: bounds. :return: metric name -> within its bounds."""
    bounds = {
        "ego_lon_acceleration": (config.min_lon_accel, config.max_lon_accel),
        "ego_lat_acceleration": (-config.max_abs_lat_accel, config.max_abs_lat_accel),
        "ego_jerk": (-config.max_abs_mag_jerk, config.max_abs_mag_jerk),
        "ego_lon_jerk": (-config.max_abs_lon_jerk, config.max_abs_lon_jerk),
        "ego_yaw_acceleration": (-config.max_abs_yaw_accel, config.max_abs_yaw_accel),
        "ego_yaw_rate": (-config.max_abs_yaw_rate, config.max_abs_yaw_rate),
    }
    return {k: bool(np.all((signals[k] > lo) & (signals[k] < hi))) for k, (lo, hi) in bounds.items()}


def ego_is_comfortable(
    states: np.ndarray,
    timestamps_us: np.ndarray,
    dt: float,
    config: ComfortConfig = ComfortConfig(),
    previous_state: Optional[np.ndarray] = None,
) -> float:
    """:param states: [S, EgoIndex.SIZE]. :param timestamps_us: [S]. :param dt: [s]. :param config: bounds.
    :param previous_state: the state before the first sample (see :func:`comfort_signals`).
    :return: 1.0 if all six signals stay within their bounds, else 0.0."""
    signals = comfort_signals(states, timestamps_us, dt, previous_state=previous_state)
    return float(all(comfort_within_bounds(signals, config).values()))
