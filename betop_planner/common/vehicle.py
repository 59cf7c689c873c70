"""Vehicle parameters (nuPlan's Chrysler Pacifica) and rear-axle / box-centre conversions."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class VehicleParameters:
    """Box and axle geometry of a vehicle; ego poses refer to the rear axle, as in nuPlan.

    :param width: [m] width of the box around the vehicle.
    :param front_length: [m] rear axle to front bumper.
    :param rear_length: [m] rear axle to rear bumper.
    :param wheel_base: [m] distance between the axles.
    :param cog_position_from_rear_axle: [m] rear axle to centre of gravity.
    :param height: [m] box height.
    """

    width: float
    front_length: float
    rear_length: float
    wheel_base: float
    cog_position_from_rear_axle: float
    height: float = 1.777

    @property
    def length(self) -> float:
        """:return: [m] bumper-to-bumper length."""
        return self.front_length + self.rear_length

    @property
    def half_width(self) -> float:
        """:return: [m] half the width."""
        return self.width / 2.0

    @property
    def rear_axle_to_center(self) -> float:
        """:return: [m] longitudinal offset from the rear axle to the box centre."""
        return self.length / 2.0 - self.rear_length


PACIFICA = VehicleParameters(
    width=1.1485 * 2.0,
    front_length=4.049,
    rear_length=1.127,
    wheel_base=3.089,
    cog_position_from_rear_axle=1.67,
    height=1.777,
)


def rear_axle_to_center(poses: np.ndarray, vehicle: VehicleParameters = PACIFICA) -> np.ndarray:
    """Shift rear-axle poses to box-centre poses.

    :param poses: [..., 3] (x, y, heading) of the rear axle.
    :param vehicle: vehicle geometry.
    :return: [..., 3] (x, y, heading) of the box centre.
    """
    poses = np.asarray(poses, dtype=np.float64)
    out = poses.copy()
    out[..., 0] += vehicle.rear_axle_to_center * np.cos(poses[..., 2])
    out[..., 1] += vehicle.rear_axle_to_center * np.sin(poses[..., 2])
    return out


def center_to_rear_axle(poses: np.ndarray, vehicle: VehicleParameters = PACIFICA) -> np.ndarray:
    """Shift box-centre poses to rear-axle poses (inverse of :func:`rear_axle_to_center`).

    :param poses: [..., 3] (x, y, heading) of the box centre.
    :param vehicle: vehicle geometry.
    :return: [..., 3] (x, y, heading) of the rear axle.
    """
    poses = np.asarray(poses, dtype=np.float64)
    out = poses.copy()
    out[..., 0] -= vehicle.rear_axle_to_center * np.cos(poses[..., 2])
    out[..., 1] -= vehicle.rear_axle_to_center * np.sin(poses[..., 2])
    return out
