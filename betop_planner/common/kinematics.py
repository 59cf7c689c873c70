"""Complete ego states from poses: velocities, accelerations and steering by finite differences.

Used wherever a path with timing exists but the full nuPlan ego state is needed (expert logs,
baseline planners, planner outputs).
"""

from __future__ import annotations

import numpy as np

from betop_planner.common.geometry import unwrap_heading, wrap_angle
from betop_planner.common.state import DT, EgoIndex
from betop_planner.common.vehicle import PACIFICA, VehicleParameters


def _gradient(x: np.ndarray, dt: float) -> np.ndarray:
    # central differences inside, one-sided at the ends; needs >= 2 samples along axis -2
    if x.shape[-2] < 2:
        return np.zeros_like(x)
    return np.gradient(x, dt, axis=-2)


def ego_states_from_poses(poses: np.ndarray, dt: float = DT, vehicle: VehicleParameters = PACIFICA) -> np.ndarray:
    """Full ego states along timed rear-axle poses.

    Velocity and acceleration are expressed in the body frame of each pose; steering follows the
    kinematic bicycle relation ``tan(delta) = L * yaw_rate / v`` (zero when nearly standing).

    :param poses: [..., T, 3] rear-axle (x, y, heading) at a fixed step, T >= 2.
    :param dt: [s] step.
    :param vehicle: vehicle geometry (wheel base).
    :return: [..., T, EgoIndex.SIZE] states.
    """
    poses = np.asarray(poses, dtype=np.float64)
    if poses.shape[-1] != 3 or poses.ndim < 2 or poses.shape[-2] < 2:
        raise ValueError(f"poses must be [..., T>=2, 3], got {poses.shape}")
    heading = unwrap_heading(poses[..., 2], axis=-1)
    vel_w = _gradient(poses[..., :2], dt)  # [..., T, 2] world frame
    acc_w = _gradient(vel_w, dt)
    c, s = np.cos(heading), np.sin(heading)
    vx = c * vel_w[..., 0] + s * vel_w[..., 1]
    vy = -s * vel_w[..., 0] + c * vel_w[..., 1]
    ax = c * acc_w[..., 0] + s * acc_w[..., 1]
    ay = -s * acc_w[..., 0] + c * acc_w[..., 1]
    yaw_rate = _gradient(heading[..., None], dt)[..., 0]
    moving = np.abs(vx) > 0.2
    steering = np.where(moving, np.arctan(vehicle.wheel_base * yaw_rate / np.where(moving, vx, 1.0)), 0.0)
    steering_rate = _gradient(steering[..., None], dt)[..., 0]
    out = np.zeros(poses.shape[:-1] + (EgoIndex.SIZE,))
    out[..., EgoIndex.X] = poses[..., 0]
    out[..., EgoIndex.Y] = poses[..., 1]
    out[..., EgoIndex.HEADING] = wrap_angle(heading)
    out[..., EgoIndex.VX] = vx
    out[..., EgoIndex.VY] = vy
    out[..., EgoIndex.AX] = ax
    out[..., EgoIndex.AY] = ay
    out[..., EgoIndex.STEERING] = steering
    out[..., EgoIndex.STEERING_RATE] = steering_rate
    return out
