"""What nuPlan's metric engine reads from a simulation history, as arrays.

nuPlan's ``SimulationHistory`` holds one sample per planner call: the ego state, the
observation and the trajectory at iterations ``0 .. I-2`` of an ``I``-iteration scenario (the
state reached after the last propagation is never stored; see
``nuplan/planning/simulation/simulation.py``, ``propagate``). Every closed-loop metric therefore
runs over ``I - 1`` ego states, while ``scenario.get_expert_ego_trajectory()`` spans all ``I``.
:func:`metric_samples` reproduces that split over our :class:`SimulationHistory`.

Ego quantities follow ``nuplan/common/actor_state/{ego_state,dynamic_car_state,car_footprint}.py``:
the footprint is the Pacifica box around the geometric centre, ``speed`` is the magnitude of the
rear-axle velocity, and the "centre" acceleration adds the rigid-body shift
``d * (yaw_rate^2 + yaw_accel)`` to the rear-axle longitudinal acceleration (``d`` = rear axle to
centre), exactly as ``get_acceleration_shifted`` does. Yaw rate is the kinematic-bicycle value
``vx * tan(steering) / wheel_base`` and yaw acceleration its backward difference, as nuPlan's
``KinematicBicycleModel.propagate_state`` sets them (the first sample's against the log state before
iteration 0, which nuPlan's initial ego state of a synthetic scenario carries too).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from betop_planner.common.geometry import box_corners
from betop_planner.common.state import AgentIndex, AgentType, EgoIndex
from betop_planner.common.vehicle import PACIFICA, VehicleParameters, rear_axle_to_center
from betop_planner.history import SimulationHistory
from betop_planner.scene import AgentTracks

MICROSECONDS_PER_SECOND = 1_000_000


class MetricInputError(ValueError):
    """A history cannot be scored (too short, inconsistent shapes, missing expert future)."""


@dataclass(frozen=True)
class EgoSamples:
    """Ego over the metric samples.

    :param timestamps_us: [S] sample times [us] (integers, as nuPlan's ``TimePoint.time_us``).
    :param states: [S, EgoIndex.SIZE] rear-axle states.
    :param rear_axle: [S, 3] rear-axle poses.
    :param center: [S, 3] box-centre poses.
    :param corners: [S, 4, 2] footprint corners FL, RL, RR, FR (nuPlan's ``all_corners`` order).
    :param speed: [S] magnitude of the rear-axle velocity [m/s].
    :param length: [m] footprint length.
    :param width: [m] footprint width.
    """

    timestamps_us: np.ndarray
    states: np.ndarray
    rear_axle: np.ndarray
    center: np.ndarray
    corners: np.ndarray
    speed: np.ndarray
    length: float
    width: float

    @property
    def num_samples(self) -> int:
        """:return: S."""
        return int(self.states.shape[0])


@dataclass(frozen=True)
class AgentSamples:
    """Observed tracks over the metric samples.

    :param ids: [N] track ids.
    :param types: [N] AgentType values.
    :param sizes: [N, 2] (length, width).
    :param poses: [N, S, 3] box-centre poses.
    :param speed: [N, S] speed [m/s]; 0 for static objects (nuPlan's non-``Agent`` tracks).
    :param valid: [N, S] observed.
    :param is_static: [N] True for static objects (nuPlan ``StaticObject``: no velocity).
    """

    ids: np.ndarray
    types: np.ndarray
    sizes: np.ndarray
    poses: np.ndarray
    speed: np.ndarray
    valid: np.ndarray
    is_static: np.ndarray


def timestamps_us(num_samples: int, dt: float) -> np.ndarray:
    """:param num_samples: S. :param dt: [s] step. :return: [S] integer microsecond timestamps."""
    return np.round(np.arange(num_samples) * dt * MICROSECONDS_PER_SECOND).astype(np.int64)


def num_metric_samples(history: SimulationHistory) -> int:
    """Number of samples nuPlan's metrics see: one per planner call.

    :param history: the run.
    :return: ``len(history.trajectories)`` when the planner was called (I - 1 for a full run), else I.
    """
    calls = len(history.trajectories)
    count = min(calls, history.num_iterations) if calls > 0 else history.num_iterations
    if count < 2:
        raise MetricInputError(f"scenario '{history.log.scenario_id}': {count} metric samples; at least 2 are needed")
    return count


def ego_samples(states: np.ndarray, dt: float, vehicle: VehicleParameters = PACIFICA) -> EgoSamples:
    """Ego footprint and kinematics at each sample.

    :param states: [S, EgoIndex.SIZE] rear-axle states.
    :param dt: [s] sample step.
    :param vehicle: ego geometry.
    :return: the samples.
    """
    states = np.asarray(states, dtype=np.float64)
    if states.ndim != 2 or states.shape[1] != EgoIndex.SIZE:
        raise MetricInputError(f"ego states must be [S, {int(EgoIndex.SIZE)}], got {states.shape}")
    rear = states[:, [EgoIndex.X, EgoIndex.Y, EgoIndex.HEADING]]
    center = rear_axle_to_center(rear, vehicle)
    corners = box_corners(center, vehicle.length, vehicle.width)  # [S, 4, 2]
    speed = np.hypot(states[:, EgoIndex.VX], states[:, EgoIndex.VY])
    return EgoSamples(
        timestamps_us=timestamps_us(len(states), dt),
        states=states,
        rear_axle=rear,
        center=center,
        corners=corners,
        speed=speed,
        length=vehicle.length,
        width=vehicle.width,
    )


def ego_yaw_rate_and_accel(
    states: np.ndarray, dt: float, vehicle: VehicleParameters = PACIFICA, previous_state: Optional[np.ndarray] = None
) -> np.ndarray:
    """Kinematic-bicycle yaw rate and its backward-difference rate of change.

    :param states: [S, EgoIndex.SIZE] rear-axle states.
    :param dt: [s] step.
    :param vehicle: ego geometry (wheel base).
    :param previous_state: [EgoIndex.SIZE] the state ``dt`` before the first sample (the log's, before
        iteration 0): the first yaw acceleration is its backward difference, as nuPlan's initial ego
        state carries it (``betop_planner.nuplan.world.scenario``). None: the first sample repeats the
        second's, as nothing earlier is known.
    :return: [S, 2] (yaw rate [rad/s], yaw acceleration [rad/s^2]).
    """
    omega = states[:, EgoIndex.VX] * np.tan(states[:, EgoIndex.STEERING]) / vehicle.wheel_base  # [S]
    alpha = np.zeros_like(omega)
    if len(omega) > 1:
        alpha[1:] = np.diff(omega) / dt
        alpha[0] = alpha[1]
    if previous_state is not None and len(omega):
        prev = np.asarray(previous_state, dtype=np.float64)
        alpha[0] = (omega[0] - prev[EgoIndex.VX] * np.tan(prev[EgoIndex.STEERING]) / vehicle.wheel_base) / dt
    return np.stack([omega, alpha], -1)


def center_acceleration(
    states: np.ndarray, dt: float, vehicle: VehicleParameters = PACIFICA, previous_state: Optional[np.ndarray] = None
) -> np.ndarray:
    """nuPlan's ``DynamicCarState.center_acceleration_2d``.

    :param states: [S, EgoIndex.SIZE] rear-axle states.
    :param dt: [s] step.
    :param vehicle: ego geometry.
    :param previous_state: the state before the first sample (see :func:`ego_yaw_rate_and_accel`).
    :return: [S, 2] body-frame (longitudinal, lateral) acceleration at the box centre.
    """
    rates = ego_yaw_rate_and_accel(states, dt, vehicle, previous_state)
    shift = vehicle.rear_axle_to_center * (rates[:, 0] ** 2 + rates[:, 1])
    return np.stack([states[:, EgoIndex.AX] + shift, states[:, EgoIndex.AY]], -1)


def agent_samples(agents: AgentTracks, num_samples: int) -> AgentSamples:
    """Tracks over the first ``num_samples`` steps.

    :param agents: simulated tracks (time axis = iterations).
    :param num_samples: S.
    :return: the samples.
    """
    if agents.num_steps < num_samples:
        raise MetricInputError(f"agent tracks span {agents.num_steps} steps, {num_samples} metric samples needed")
    st = agents.states[:, :num_samples]  # [N, S, 5]
    is_static = agents.types == int(AgentType.STATIC)
    speed = np.hypot(st[..., AgentIndex.VX], st[..., AgentIndex.VY])
    speed = np.where(is_static[:, None], 0.0, speed)
    return AgentSamples(
        ids=agents.ids,
        types=agents.types,
        sizes=agents.sizes,
        poses=st[..., [AgentIndex.X, AgentIndex.Y, AgentIndex.HEADING]],
        speed=speed,
        valid=agents.valid[:, :num_samples],
        is_static=is_static,
    )


def boxes_intersect(
    pose_a: np.ndarray,
    length_a: float | np.ndarray,
    width_a: float | np.ndarray,
    pose_b: np.ndarray,
    length_b: float | np.ndarray,
    width_b: float | np.ndarray,
) -> np.ndarray:
    """Oriented-box intersection by the separating-axis test, batched; touching counts (shapely ``intersects``).

    :param pose_a: [..., 3] centres of the first boxes.
    :param length_a: [...] lengths (broadcast).
    :param width_a: [...] widths (broadcast).
    :param pose_b: [..., 3] centres of the second boxes.
    :param length_b: [...] lengths.
    :param width_b: [...] widths.
    :return: [...] bool.
    """
    pose_a = np.asarray(pose_a, dtype=np.float64)
    pose_b = np.asarray(pose_b, dtype=np.float64)
    # the four test axes: a's length axis (ca, sa) and width axis (-sa, ca), b's likewise
    ca, sa = np.cos(pose_a[..., 2]), np.sin(pose_a[..., 2])
    cb, sb = np.cos(pose_b[..., 2]), np.sin(pose_b[..., 2])
    ha, wa = np.asarray(length_a) / 2.0, np.asarray(width_a) / 2.0
    hb, wb = np.asarray(length_b) / 2.0, np.asarray(width_b) / 2.0
    dx, dy = pose_b[..., 0] - pose_a[..., 0], pose_b[..., 1] - pose_a[..., 1]
    # Each projection is a two-term dot product written out (x1 * x2 + y1 * y2, the order a sum
    # over a last axis of 2 takes, so the answers are the same bit for bit): a reduction over
    # rows of two costs several times the arithmetic. Per axis: the projections of a's length and
    # width axes, of b's, and of the centre offset.
    projections = (
        (ca * ca + sa * sa, -sa * ca + ca * sa, cb * ca + sb * sa, -sb * ca + cb * sa, dx * ca + dy * sa),  # a's length axis
        (ca * -sa + sa * ca, sa * sa + ca * ca, cb * -sa + sb * ca, -sb * -sa + cb * ca, dx * -sa + dy * ca),  # a's width axis
        (ca * cb + sa * sb, -sa * cb + ca * sb, cb * cb + sb * sb, -sb * cb + cb * sb, dx * cb + dy * sb),  # b's length axis
        (ca * -sb + sa * cb, -sa * -sb + ca * cb, cb * -sb + sb * cb, sb * sb + cb * cb, dx * -sb + dy * cb),  # b's width axis
    )
    separated = np.zeros(np.broadcast_shapes(dx.shape, np.shape(ha), np.shape(hb)), dtype=bool)
    for a_length, a_width, b_length, b_width, offset in projections:
        ra = ha * np.abs(a_length) + wa * np.abs(a_width)
        rb = hb * np.abs(b_length) + wb * np.abs(b_width)
        # a small tolerance keeps exactly touching boxes "intersecting" despite rounding
        separated |= np.abs(offset) > ra + rb + 1e-9
    return ~separated


def relative_angle(ego_pose: np.ndarray, points: np.ndarray) -> np.ndarray:
    """nuPlan's ``get_agent_relative_angle``: angle between ego's heading and the direction to a point.

    :param ego_pose: [..., 3] ego pose (rear axle).
    :param points: [..., 2] points (broadcast).
    :return: [...] angle in [0, pi]; NaN where the point coincides with ego.
    """
    d = np.asarray(points, dtype=np.float64) - np.asarray(ego_pose)[..., :2]
    norm = np.linalg.norm(d, axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        cos = (np.cos(ego_pose[..., 2]) * d[..., 0] + np.sin(ego_pose[..., 2]) * d[..., 1]) / norm
        # nuPlan takes arccos of the raw dot product: values a rounding error above 1 become NaN there too
        return np.arccos(cos)
