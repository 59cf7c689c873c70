"""LQR trajectory tracker for the kinematic bicycle, batched (nuPlan's ``LQRTracker``).

As in nuPlan the problem is split in two one-step LQR problems:

- longitudinal: state velocity, input acceleration held over the tracking horizon, target the
  reference velocity one horizon ahead;
- lateral: state (lateral error, heading error, steering angle), input steering rate held over
  the horizon, dynamics linearised along the velocity the longitudinal command produces and
  the reference curvature; target zero error at the end of the horizon.

Near standstill (reference and ego both below ``stopping_velocity``) a proportional speed
controller with zero steering rate replaces the LQR.

The reference velocity and curvature come from nuPlan's regularised least-squares fit of the
whole reference (resampled at ``discretization_time``). nuPlan states both fits over
(initial value, derivative profile); the same minimisers are found here over the profiles
themselves, which makes both normal matrices banded: the velocity one is shared by the whole
batch, the curvature ones are chained into a single banded solve. The horizon products of the
lateral dynamics are written in closed form and, since they depend on the ego only through its
speed (quadratically), precomputed per reference and time. No step loops over batch items.

Each function reproduces nuPlan's ``LQRTracker.track_trajectory`` for every item of the batch
(checked against the devkit to ~1e-12 in closed loop).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Tuple, cast

import numpy as np
from scipy.linalg import solveh_banded

from betop_planner.common.geometry import wrap_angle
from betop_planner.common.kinematic_bicycle import BicycleState, CommandIndex
from betop_planner.common.state import EgoIndex
from betop_planner.common.vehicle import PACIFICA, VehicleParameters

# Small weight on the initial curvature (nuPlan's INITIAL_CURVATURE_PENALTY): keeps the curvature
# fit well posed when the reference stands still and the heading data carry no information.
INITIAL_CURVATURE_PENALTY = 1e-10
_TIME_EPS = 1e-6  # [s] slack when comparing times on the discretisation grid
# How the velocity fit regularises the accelerations: nuPlan's LQRTracker penalises the
# differences of consecutive accelerations (jerk); tuplan_garage's BatchLQRTracker builds that
# difference matrix with its +1 entries overwritten (all but the last row's), so it penalises
# every acceleration itself except the last two, and the difference of those two.
VELOCITY_FIT_NUPLAN = "nuplan"
VELOCITY_FIT_TUPLAN = "tuplan_garage"
VELOCITY_FITS = (VELOCITY_FIT_NUPLAN, VELOCITY_FIT_TUPLAN)


@dataclass(frozen=True)
class LQRParameters:
    """Tuning of the LQR tracker (nuPlan's ``lqr_tracker.yaml`` defaults).

    :param q_longitudinal: (velocity,) state weight of the longitudinal problem.
    :param r_longitudinal: (acceleration,) input weight of the longitudinal problem.
    :param q_lateral: (lateral error, heading error, steering angle) state weights.
    :param r_lateral: (steering rate,) input weight of the lateral problem.
    :param discretization_time: [s] step of the linearised dynamics and of the reference fit.
    :param tracking_horizon: number of discretisation steps the commands are held for (> 1).
    :param jerk_penalty: regularisation of the velocity fit (acceleration differences).
    :param curvature_rate_penalty: regularisation of the curvature fit (curvature rate).
    :param stopping_proportional_gain: [1/s] gain of the standstill speed controller.
    :param stopping_velocity: [m/s] below this (reference and ego) the standstill controller acts.
    :param velocity_fit: the velocity fit's regulariser, ``VELOCITY_FIT_NUPLAN`` (jerk) or
        ``VELOCITY_FIT_TUPLAN`` (tuplan_garage's batched tracker, see ``VELOCITY_FITS``).
    """

    q_longitudinal: Tuple[float, ...] = (10.0,)
    r_longitudinal: Tuple[float, ...] = (1.0,)
    q_lateral: Tuple[float, ...] = (1.0, 10.0, 0.0)
    r_lateral: Tuple[float, ...] = (1.0,)
    discretization_time: float = 0.1
    tracking_horizon: int = 10
    jerk_penalty: float = 1e-4
    curvature_rate_penalty: float = 1e-2
    stopping_proportional_gain: float = 0.5
    stopping_velocity: float = 0.2
    velocity_fit: str = VELOCITY_FIT_NUPLAN

    def __post_init__(self) -> None:
        if self.velocity_fit not in VELOCITY_FITS:
            raise ValueError(f"LQRParameters.velocity_fit must be one of {VELOCITY_FITS}, got {self.velocity_fit!r}")
        for name, size in (("q_longitudinal", 1), ("r_longitudinal", 1), ("q_lateral", 3), ("r_lateral", 1)):
            value = tuple(float(v) for v in np.atleast_1d(getattr(self, name)))
            if len(value) != size:
                raise ValueError(f"LQRParameters.{name} must hold {size} weight(s), got {len(value)}")
            if not all(np.isfinite(value)):
                raise ValueError(f"LQRParameters.{name} must be finite, got {value}")
            lower_ok = all(v > 0.0 for v in value) if name.startswith("r_") else all(v >= 0.0 for v in value)
            if not lower_ok:
                kind = "positive (R must be positive definite)" if name.startswith("r_") else ">= 0"
                raise ValueError(f"LQRParameters.{name} must be {kind}, got {value}")
            object.__setattr__(self, name, value)
        if int(self.tracking_horizon) != self.tracking_horizon or self.tracking_horizon < 2:
            # with a horizon of one step the steering rate cannot reach the lateral error
            raise ValueError(f"LQRParameters.tracking_horizon must be an integer > 1, got {self.tracking_horizon}")
        object.__setattr__(self, "tracking_horizon", int(self.tracking_horizon))
        for name in (
            "discretization_time",
            "jerk_penalty",
            "curvature_rate_penalty",
            "stopping_proportional_gain",
            "stopping_velocity",
        ):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0.0):
                raise ValueError(f"LQRParameters.{name} must be positive, got {value}")


@dataclass(frozen=True)
class ReferenceProfiles:
    """A batch of references with their fitted velocity and curvature.

    :param poses: [B, R, 3] reference rear-axle poses as given (time 0 first).
    :param poses_dt: [s] step of ``poses``.
    :param velocity: [B, M] fitted speed at ``k * fit_dt`` for k < M (M = fitted poses - 1).
    :param curvature: [B, M] fitted curvature [1/m] at the same times.
    :param fit_dt: [s] step of the fit (the tracker's discretisation time).
    """

    poses: np.ndarray
    poses_dt: float
    velocity: np.ndarray
    curvature: np.ndarray
    fit_dt: float

    @property
    def duration_s(self) -> float:
        """:return: [s] time covered by the reference poses."""
        return (self.poses.shape[1] - 1) * self.poses_dt


# ---------------------------------------------------------------------------------------------
# Sampling along the time axis
# ---------------------------------------------------------------------------------------------


def _interp_weights(times: np.ndarray, dt: float, num: int) -> Tuple[np.ndarray, np.ndarray]:
    # index and weight of linear interpolation on a grid k * dt, clamped to the ends (as np.interp)
    if num == 1:
        return np.zeros(np.shape(times), dtype=np.int64), np.zeros(np.shape(times))
    u = np.clip(np.asarray(times, dtype=np.float64) / dt, 0.0, num - 1)
    nearest = np.round(u)
    u = np.where(np.abs(u - nearest) < 1e-9, nearest, u)  # k * dt / dt lands on k, not k - 1 + 0.9999
    idx = np.minimum(np.floor(u).astype(np.int64), num - 2)
    return idx, u - idx


def _interp_values(values: np.ndarray, dt: float, times: np.ndarray) -> np.ndarray:
    """:param values: [B, M]; :param times: [...] shared by the batch; :return: [B, ...]."""
    idx, w = _interp_weights(times, dt, values.shape[1])
    if values.shape[1] == 1 or not w.any():  # on the grid (the usual case): a plain gather
        return values[:, idx]
    return values[:, idx] * (1.0 - w) + values[:, idx + 1] * w


def _interp_poses(poses: np.ndarray, dt: float, times: np.ndarray) -> np.ndarray:
    """:param poses: [B, R, 3]; :param times: [K] shared by the batch; :return: [B, K, 3]."""
    idx, w = _interp_weights(times, dt, poses.shape[1])
    if poses.shape[1] == 1 or not w.any():  # on the grid (the usual case): a plain gather
        return poses[:, idx]
    start, end = poses[:, idx], poses[:, idx + 1]  # [B, K, 3]
    out = start + (end - start) * w[:, None]
    # headings along the shorter arc between neighbouring samples (nuPlan unwraps, the same thing)
    out[..., 2] = wrap_angle(start[..., 2] + wrap_angle(end[..., 2] - start[..., 2]) * w)
    return out


def resample_reference_poses(poses: np.ndarray, poses_dt: float, fit_dt: float) -> np.ndarray:
    """Resample timed poses at the tracker's discretisation, from time 0 to the last full step.

    Follows nuPlan's resampling of the reference: samples at ``k * fit_dt`` for as long as they
    stay within the trajectory (the end is included when it falls on the grid).

    :param poses: [B, R, 3] poses at ``poses_dt``.
    :param poses_dt: [s] their step.
    :param fit_dt: [s] the step to resample to.
    :return: [B, N, 3] resampled poses.
    """
    if abs(poses_dt - fit_dt) < 1e-12:
        return poses
    duration = (poses.shape[1] - 1) * poses_dt
    num = int(np.floor(duration / fit_dt + _TIME_EPS)) + 1
    return _interp_poses(poses, poses_dt, fit_dt * np.arange(num))


# ---------------------------------------------------------------------------------------------
# Reference fit (nuPlan's tracker_utils least squares, over the profiles)
# ---------------------------------------------------------------------------------------------


def _velocity_fit_bands(num: int, velocity_fit: str) -> np.ndarray:
    """Upper banded storage of the regulariser's ``D^T D`` over the speeds (times dt^2).

    :param num: number of speeds M.
    :param velocity_fit: ``VELOCITY_FIT_NUPLAN`` (second differences of the speeds: the jerk) or
        ``VELOCITY_FIT_TUPLAN`` (first differences but for the last row, a second difference).
    :return: [3, M]: row 2 the diagonal, row 1 the first and row 0 the second superdiagonal.
    """
    bands = np.zeros((3, num))
    if num < 3:
        return bands
    if velocity_fit == VELOCITY_FIT_NUPLAN:
        bands[2, :-2] += 1.0
        bands[2, 1:-1] += 4.0
        bands[2, 2:] += 1.0
        bands[1, 1:-1] -= 2.0
        bands[1, 2:] -= 2.0
        bands[0, 2:] = 1.0
        return bands
    # rows j < M - 3: a_j = (v_{j+1} - v_j) / dt alone
    first = num - 3
    bands[2, :first] += 1.0
    bands[2, 1 : first + 1] += 1.0
    bands[1, 1 : first + 1] -= 1.0
    # the last row: a_{M-2} - a_{M-3}, a second difference of the last three speeds
    bands[2, -3:] += (1.0, 4.0, 1.0)
    bands[1, -2:] -= 2.0
    bands[0, -1] += 1.0
    return bands


def fit_velocity_profile(poses: np.ndarray, dt: float, jerk_penalty: float, velocity_fit: str = VELOCITY_FIT_NUPLAN) -> np.ndarray:
    """Speed profile of timed poses by nuPlan's jerk-regularised least squares.

    Minimises ``sum_k |d_k - dt v_k u_k|^2 + jerk_penalty * sum_j (a_{j+1} - a_j)^2`` with
    ``d_k`` the k-th displacement, ``u_k`` the unit heading at its start and ``a_j`` the
    accelerations ``(v_{j+1} - v_j) / dt``. The (pentadiagonal) normal matrix does not depend on
    the headings, so one banded factorisation serves the whole batch.

    :param poses: [B, N, 3] poses at step ``dt``, N >= 2.
    :param dt: [s] step.
    :param jerk_penalty: weight of the squared acceleration differences.
    :param velocity_fit: the regulariser (``VELOCITY_FITS``; nuPlan's jerk by default).
    :return: [B, N - 1] speeds at times ``k * dt``.
    """
    displacement = np.diff(poses[..., :2], axis=1)  # [B, M, 2]
    heading = poses[:, :-1, 2]  # [B, M]
    along = displacement[..., 0] * np.cos(heading) + displacement[..., 1] * np.sin(heading)  # [B, M]
    num = along.shape[1]
    # upper banded storage of dt^2 I + (jerk_penalty / dt^2) D^T D (D: the regulariser over the speeds)
    bands = (jerk_penalty / dt**2) * _velocity_fit_bands(num, velocity_fit)
    bands[2] += dt**2
    return solveh_banded(bands, dt * along.T, check_finite=False).T  # [B, M]


def fit_curvature_profile(
    poses: np.ndarray,
    velocity: np.ndarray,
    dt: float,
    curvature_rate_penalty: float,
    initial_curvature_penalty: float = INITIAL_CURVATURE_PENALTY,
) -> np.ndarray:
    """Curvature profile of timed poses by nuPlan's curvature-rate-regularised least squares.

    Minimises ``sum_k (dt v_k kappa_k - dh_k)^2 + curvature_rate_penalty * sum_k
    ((kappa_{k+1} - kappa_k) / dt)^2 + initial_curvature_penalty * kappa_0^2`` with ``dh_k``
    the wrapped heading displacements. The normal matrix is tridiagonal; the batch's systems are
    chained into one banded system with no coupling between items and solved in one call.

    :param poses: [B, N, 3] poses at step ``dt``.
    :param velocity: [B, N - 1] fitted speeds (:func:`fit_velocity_profile`).
    :param dt: [s] step.
    :param curvature_rate_penalty: weight of the squared curvature rate.
    :param initial_curvature_penalty: small weight on the initial curvature.
    :return: [B, N - 1] curvatures [1/m] at times ``k * dt``.
    """
    heading_change = wrap_angle(np.diff(poses[..., 2], axis=1))  # [B, M]
    batch, num = heading_change.shape
    rate_weight = curvature_rate_penalty / dt**2
    neighbours = np.full(num, 2.0)  # how many curvature differences touch each entry
    neighbours[[0, -1]] = 1.0
    if num == 1:
        neighbours[:] = 0.0
    diagonal = np.broadcast_to(rate_weight * neighbours, (batch, num)) + (dt * velocity) ** 2  # [B, M]
    diagonal[:, 0] += initial_curvature_penalty
    above = np.full((batch, num), -rate_weight)  # [B, M]; entry i couples i - 1 and i
    above[:, 0] = 0.0  # the first entry of each item couples to nothing before it
    bands = np.stack([above.ravel(), diagonal.ravel()])  # [2, B * M]
    rhs = (dt * velocity * heading_change).ravel()  # [B * M]
    return solveh_banded(bands, rhs, check_finite=False).reshape(batch, num)


def fit_reference_profiles(reference_poses: np.ndarray, reference_dt: float, params: LQRParameters = LQRParameters()) -> ReferenceProfiles:
    """Validate a batch of references and fit their velocity and curvature (once per reference).

    :param reference_poses: [B, R, 3] rear-axle (x, y, heading) at ``reference_dt``, time 0 first.
    :param reference_dt: [s] step of the reference.
    :param params: tracker tuning (discretisation and fit penalties).
    :return: the fitted profiles.
    """
    poses = np.asarray(reference_poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[2] != 3 or poses.shape[0] < 1:
        raise ValueError(f"reference_poses must be [B, R, 3] (x, y, heading), got {poses.shape}")
    if not (np.isfinite(reference_dt) and reference_dt > 0.0):
        raise ValueError(f"reference_dt must be a positive number of seconds, got {reference_dt}")
    bad = ~np.isfinite(poses)
    if bad.any():
        items, steps = np.nonzero(bad.any(-1))
        raise ValueError(f"reference_poses hold non-finite values (item, step): {list(zip(items[:5].tolist(), steps[:5].tolist()))}")
    dt = params.discretization_time
    fitted = resample_reference_poses(poses, float(reference_dt), dt)
    if fitted.shape[1] < 2:
        raise ValueError(f"reference covers {(poses.shape[1] - 1) * reference_dt:.3f} s; the fit needs at least one discretization step of {dt} s")
    velocity = fit_velocity_profile(fitted, dt, params.jerk_penalty, params.velocity_fit)
    curvature = fit_curvature_profile(fitted, velocity, dt, params.curvature_rate_penalty)
    return ReferenceProfiles(poses=poses, poses_dt=float(reference_dt), velocity=velocity, curvature=curvature, fit_dt=dt)


def longitudinal_gain(params: LQRParameters) -> float:
    """Gain of nuPlan's one-step longitudinal LQR: ``a = gain * (v_ref - v)``.

    With the acceleration held over the horizon, ``v_H = v_0 + (H dt) a``; minimising
    ``q (v_H - v_ref)^2 + r a^2`` gives ``gain = H dt q / ((H dt)^2 q + r)``.

    :param params: tracker tuning.
    :return: [1/s] the gain.
    """
    reach = params.tracking_horizon * params.discretization_time
    (q_v,), (r_a,) = params.q_longitudinal, params.r_longitudinal
    return reach * q_v / (reach * reach * q_v + r_a)


@lru_cache(maxsize=8)
def horizon_weights(horizon: int) -> np.ndarray:
    """Coefficients that turn the sums of the lateral horizon model into dot products.

    Along the linearisation speed ``s_j = v_0 + alpha * j`` (j < H, alpha = acceleration * dt)
    the lateral model needs sums of ``s_j`` and of ``s_j * L_j`` with ``L_j = sum_{i > j} s_i``,
    plain, weighted by j or weighted by the curvature. Both are linear in the monomials
    ``z = (v_0, alpha, v_0^2, v_0 alpha, alpha^2)``: ``s_j = z[:2] . W[:2, j]`` and
    ``s_j L_j = z[2:] . W[2:, j]``.

    :param horizon: number of horizon steps H.
    :return: [5, H] weights W.
    """
    j = np.arange(horizon, dtype=np.float64)
    later_count = horizon - 1.0 - j  # number of steps i > j
    later_index_sum = (horizon - 1.0) * horizon / 2.0 - j * (j + 1.0) / 2.0  # sum of i over i > j
    weights = np.stack([np.ones(horizon), j, later_count, later_index_sum + j * later_count, j * later_index_sum])
    weights.flags.writeable = False  # shared through the cache
    return weights


@dataclass(frozen=True)
class HorizonModel:
    """Constant part of the lateral horizon model for one tuning and wheel base.

    :param model: [5, 7] map from the monomials z to (A01, A12, A02, b0, b1, q0 b0, q1 b1), with
        (q0, q1) the lateral and heading error weights.
    :param drift: [5, 2] map from ``z * (curvature @ horizon_weights(H).T)`` to (g0, g1).
    """

    model: np.ndarray
    drift: np.ndarray


@lru_cache(maxsize=8)
def horizon_model(params: LQRParameters, wheel_base: float) -> HorizonModel:
    """Precompute the constant part of :func:`lateral_horizon_model`.

    :param params: tracker tuning (horizon, discretisation, lateral weights).
    :param wheel_base: [m] wheel base L.
    :return: the constant maps.
    """
    horizon, dt = params.tracking_horizon, params.discretization_time
    weights = horizon_weights(horizon)
    totals, step_weighted = weights.sum(1), weights @ np.arange(horizon, dtype=np.float64)  # [5], [5]
    linear, quadratic = slice(0, 2), slice(2, 5)
    model = np.zeros((5, 7))
    model[linear, 0] = dt * totals[linear]  # A01 = sum_j a_j, a_j = s_j dt
    model[linear, 1] = dt / wheel_base * totals[linear]  # A12 = sum_j c_j, c_j = s_j dt / L
    model[quadratic, 2] = dt**2 / wheel_base * totals[quadratic]  # A02 = sum_j c_j sum_{i > j} a_i
    model[quadratic, 3] = dt**3 / wheel_base * step_weighted[quadratic]  # b0 = dt sum_j j c_j sum_{i > j} a_i
    model[linear, 4] = dt**2 / wheel_base * step_weighted[linear]  # b1 = dt sum_j j c_j
    model[:, 5:7] = model[:, 3:5] * np.asarray(params.q_lateral[:2])  # weighted copies for the LQR gain
    drift = np.zeros((5, 2))
    drift[quadratic, 0] = -(dt**2)  # g0 = -dt^2 sum_j kappa_j s_j L_j
    drift[linear, 1] = -dt  # g1 = -dt sum_j kappa_j s_j
    model.flags.writeable = False  # shared through the cache
    drift.flags.writeable = False
    return HorizonModel(model=model, drift=drift)


def speed_monomials(initial_velocity: np.ndarray, acceleration: np.ndarray, dt: float) -> np.ndarray:
    """The monomials z = (v_0, alpha, v_0^2, v_0 alpha, alpha^2) the lateral model is linear in.

    :param initial_velocity: [...] current speed v_0.
    :param acceleration: [...] longitudinal command held over the horizon.
    :param dt: [s] discretisation step (alpha = acceleration * dt, the speed gain per step).
    :return: [..., 5] z.
    """
    alpha = acceleration * dt
    return np.stack([initial_velocity, alpha, initial_velocity**2, initial_velocity * alpha, alpha**2], -1)


def speed_monomials_in_ego_speed(ref_velocity: np.ndarray, gain: float, dt: float) -> np.ndarray:
    """The monomials z as a quadratic in the ego speed v when the LQR sets the acceleration.

    With ``acceleration = gain * (v_ref - v)``, ``alpha = beta - gamma v`` (beta = dt gain v_ref,
    gamma = dt gain), so ``z = Z[0] + v Z[1] + v^2 Z[2]``.

    :param ref_velocity: [...] reference speed one horizon ahead.
    :param gain: [1/s] :func:`longitudinal_gain`.
    :param dt: [s] discretisation step.
    :return: [3, ..., 5] Z, the coefficients of 1, v and v^2.
    """
    beta = (dt * gain) * np.asarray(ref_velocity, dtype=np.float64)
    gamma = dt * gain
    z = np.zeros((3,) + beta.shape + (5,))
    z[1, ..., 0] = 1.0  # v
    z[0, ..., 1], z[1, ..., 1] = beta, -gamma  # alpha
    z[2, ..., 2] = 1.0  # v^2
    z[1, ..., 3], z[2, ..., 3] = beta, -gamma  # v alpha
    z[0, ..., 4], z[1, ..., 4], z[2, ..., 4] = beta * beta, -2.0 * gamma * beta, gamma * gamma  # alpha^2
    return z


def lateral_horizon_model(monomials: np.ndarray, curvature_moments: np.ndarray, constants: HorizonModel) -> Tuple[np.ndarray, np.ndarray]:
    """Lateral error dynamics composed over the horizon: ``x_H = A x_0 + b u + g``.

    Step j of nuPlan's discretised model is ``I + a_j E01 + c_j E12`` on (lateral error, heading
    error, steering angle), with a_j = s_j dt and c_j = s_j dt / L along the speed
    ``s_j = v_0 + acceleration * dt * j``; the input adds ``dt`` to the steering angle and the
    reference adds ``-s_j kappa_j dt`` to the heading error. Products of these unit upper
    triangular factors are sums (E01 E12 = E02, E12 E01 = 0), so the composition is closed form:
    A = I + A01 E01 + A12 E12 + A02 E02, b = (b0, b1, H dt), g = (g0, g1, 0), linear in the
    speed monomials z.

    :param monomials: [..., 5] :func:`speed_monomials` (or coefficients of a polynomial in them).
    :param curvature_moments: [..., 5] reference curvature over the horizon times
        ``horizon_weights(H).T``.
    :param constants: :func:`horizon_model` of the tuning and wheel base.
    :return: (A01, A12, A02, b0, b1, q0 b0, q1 b1) [..., 7] and (g0, g1) [..., 2].
    """
    # tensordot runs one matrix product over all leading axes (matmul would loop over them)
    return (
        np.tensordot(monomials, constants.model, axes=1),
        np.tensordot(monomials * curvature_moments, constants.drift, axes=1),
    )


@dataclass(frozen=True)
class TrackingTargets:
    """What the tracker needs of the reference at K query times (shared by the batch).

    The lateral model depends on the ego only through its speed v: the longitudinal command is
    linear in v, so every entry of the horizon model is a quadratic in v, precomputed here as
    ``lateral_model[k, 0] + v * lateral_model[k, 1] + v^2 * lateral_model[k, 2]``.

    :param pose: [B, K, 3] reference pose at each query time.
    :param lateral_axis: [B, K, 2] unit vector to the left of the reference heading.
    :param lateral_offset: [B, K] minus the reference position along that axis, so that the
        lateral error of a point p is ``p . lateral_axis + lateral_offset``.
    :param velocity: [B, K] reference speed one tracking horizon after each query time.
    :param curvature: [B, K, H] reference curvature over the horizon's H steps.
    :param lateral_model: [K, 3, 9, B] coefficients (of 1, v, v^2) of (A01, A12, A02, b0, b1,
        q0 b0, q1 b1, g0, g1); time-major so that each step reads one block.
    :param longitudinal_gain: [1/s] :func:`longitudinal_gain` of the tuning.
    :param reference_stopping: [B, K] reference speed at or below the stopping velocity.
    :param any_stopping: [K] whether any item's reference is stopping at that time.
    """

    pose: np.ndarray
    lateral_axis: np.ndarray
    lateral_offset: np.ndarray
    velocity: np.ndarray
    curvature: np.ndarray
    lateral_model: np.ndarray
    longitudinal_gain: float
    reference_stopping: np.ndarray
    any_stopping: np.ndarray


def tracking_targets(
    profiles: ReferenceProfiles,
    times_s: np.ndarray,
    params: LQRParameters = LQRParameters(),
    vehicle: VehicleParameters = PACIFICA,
) -> TrackingTargets:
    """Sample the reference for the tracker at times measured from the reference's start.

    :param profiles: fitted reference.
    :param times_s: [K] query times [s] within the reference.
    :param params: tracker tuning.
    :param vehicle: vehicle geometry (wheel base).
    :return: the targets at each query time.
    """
    times_s = np.atleast_1d(np.asarray(times_s, dtype=np.float64))
    if not np.isfinite(times_s).all() or times_s.min() < -_TIME_EPS or times_s.max() > profiles.duration_s + _TIME_EPS:
        raise ValueError(f"tracking times {times_s.min():.3f}..{times_s.max():.3f} s lie outside the reference (0..{profiles.duration_s:.3f} s)")
    dt, horizon = params.discretization_time, params.tracking_horizon
    pose = _interp_poses(profiles.poses, profiles.poses_dt, times_s)  # [B, K, 3]
    lateral_axis = np.stack([-np.sin(pose[..., 2]), np.cos(pose[..., 2])], -1)  # [B, K, 2]
    velocity = _interp_values(profiles.velocity, dt, times_s + horizon * dt)  # [B, K]
    steps = times_s[:, None] + dt * np.arange(horizon)[None, :]  # [K, H]
    curvature = _interp_values(profiles.curvature, dt, steps)  # [B, K, H]

    # the lateral model as a quadratic in the ego speed, coefficients time-major for the loop
    constants = horizon_model(params, vehicle.wheel_base)
    moments = np.tensordot(curvature, horizon_weights(horizon), axes=([2], [1]))  # [B, K, 5]
    gain = longitudinal_gain(params)
    monomials = speed_monomials_in_ego_speed(velocity.T, gain, dt)  # [3, K, B, 5]
    model, drift = lateral_horizon_model(monomials, moments.transpose(1, 0, 2), constants)  # [3, K, B, 7 | 2]
    lateral_model = np.concatenate([model, drift], -1).transpose(1, 0, 3, 2)  # [K, 3, 9, B]
    stopping = velocity <= params.stopping_velocity
    return TrackingTargets(
        pose=pose,
        lateral_axis=lateral_axis,
        lateral_offset=-(pose[..., :2] * lateral_axis).sum(-1),
        velocity=velocity,
        curvature=curvature,
        lateral_model=np.ascontiguousarray(lateral_model),
        longitudinal_gain=gain,
        reference_stopping=stopping,
        any_stopping=cast(np.ndarray, stopping.any(0)),  # cast: a reduction of a 2-d array is an array
    )


def _wrap_if_needed(angle: np.ndarray) -> np.ndarray:
    # wrap_angle's remainder costs several times this check, and in closed loop it rarely has work
    if (np.abs(angle) >= np.pi).any():
        return wrap_angle(angle)
    return angle


def lqr_step(state: BicycleState, targets: TrackingTargets, index: int, params: LQRParameters) -> Tuple[np.ndarray, np.ndarray]:
    """Unchecked tracker core: commands for state columns against the targets' query ``index``.

    :param state: current ego columns, each [B].
    :param targets: reference targets (:func:`tracking_targets`).
    :param index: which query time of the targets is now.
    :param params: tracker tuning (the one the targets were built with).
    :return: acceleration [B] and steering rate [B] commands.
    """
    velocity, steering = state.velocity, state.steering
    ref_velocity = targets.velocity[:, index]
    axis = targets.lateral_axis[:, index]  # [B, 2]
    lateral_error = state.x * axis[:, 0] + state.y * axis[:, 1] + targets.lateral_offset[:, index]
    heading_error = _wrap_if_needed(state.heading - targets.pose[:, index, 2])

    # longitudinal one-step LQR
    accel = targets.longitudinal_gain * (ref_velocity - velocity)  # [B]

    # lateral one-step LQR along the speed the longitudinal command produces
    constant, linear, quadratic = targets.lateral_model[index]  # each [9, B]
    a01, a12, a02, b0, b1, qb0, qb1, g0, g1 = constant + velocity * (linear + velocity * quadratic)
    # error at the horizon's end with zero input; angles wrapped as nuPlan's angle_diff does (the
    # steering angle needs none: the motion model keeps it below pi / 2)
    error0 = lateral_error + a01 * heading_error + a02 * steering + g0
    error1 = _wrap_if_needed(heading_error + a12 * steering + g1)
    # u = -(b' Q b + r)^-1 b' Q e with b = (b0, b1, H dt), Q = diag(q0, q1, q2)
    q_steering = params.q_lateral[2]
    (r_s,) = params.r_lateral
    weighted_error = qb0 * error0 + qb1 * error1
    if q_steering != 0.0:  # zero in nuPlan's tuning
        reach = params.tracking_horizon * params.discretization_time
        weighted_error = weighted_error + (q_steering * reach) * steering
        r_s = r_s + q_steering * reach * reach
    steering_rate = weighted_error / (-r_s - qb0 * b0 - qb1 * b1)

    # near standstill: proportional speed control, no steering
    if targets.any_stopping[index]:
        stop = targets.reference_stopping[:, index] & (velocity <= params.stopping_velocity)
        accel = np.where(stop, params.stopping_proportional_gain * (ref_velocity - velocity), accel)
        steering_rate = np.where(stop, 0.0, steering_rate)
    return accel, steering_rate


def check_states(states: np.ndarray, batch: int) -> np.ndarray:
    """Validate a batch of ego states against the batch size of its references.

    :param states: [B, EgoIndex.SIZE] ego states.
    :param batch: expected B.
    :return: the states as float64.
    """
    states = np.asarray(states, dtype=np.float64)
    if states.shape != (batch, EgoIndex.SIZE):
        raise ValueError(f"states must be [B={batch}, {int(EgoIndex.SIZE)}] to match the references, got {states.shape}")
    if not np.isfinite(states).all():
        rows = np.unique(np.nonzero(~np.isfinite(states))[0])
        raise ValueError(f"states hold non-finite values in rows {rows[:5].tolist()}")
    return states


def track_profiles(
    states: np.ndarray,
    profiles: ReferenceProfiles,
    time_s: float,
    params: LQRParameters = LQRParameters(),
    vehicle: VehicleParameters = PACIFICA,
) -> np.ndarray:
    """LQR commands for states tracking already fitted references at a time within them.

    This is what nuPlan's tracker does when handed a trajectory that started ``time_s`` ago.

    :param states: [B, EgoIndex.SIZE] current ego states.
    :param profiles: fitted references (:func:`fit_reference_profiles`).
    :param time_s: [s] current time measured from the references' start.
    :param params: tracker tuning.
    :param vehicle: vehicle geometry (wheel base).
    :return: [B, 2] (acceleration [m/s^2], steering rate [rad/s]).
    """
    states = check_states(states, profiles.poses.shape[0])
    targets = tracking_targets(profiles, np.array([time_s]), params, vehicle)
    accel, steering_rate = lqr_step(BicycleState.from_array(states), targets, 0, params)
    out = np.empty((len(states), CommandIndex.SIZE))
    out[:, CommandIndex.ACCELERATION] = accel
    out[:, CommandIndex.STEERING_RATE] = steering_rate
    return out


def lqr_commands(
    states: np.ndarray,
    reference_poses: np.ndarray,
    reference_dt: float,
    params: LQRParameters = LQRParameters(),
    vehicle: VehicleParameters = PACIFICA,
) -> np.ndarray:
    """LQR commands (acceleration, steering rate) for a batch of egos and their references.

    :param states: [B, EgoIndex.SIZE] current ego states.
    :param reference_poses: [B, R, 3] (x, y, heading) of the reference trajectory sampled at
        ``reference_dt`` starting at the current time.
    :param reference_dt: [s] step of the reference.
    :param params: tracker tuning.
    :param vehicle: vehicle geometry (wheel base).
    :return: [B, 2] (acceleration [m/s^2], steering rate [rad/s]).
    """
    profiles = fit_reference_profiles(reference_poses, reference_dt, params)
    return track_profiles(states, profiles, 0.0, params, vehicle)
