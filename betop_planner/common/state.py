"""Array layouts of ego and agent states, and the time constants of nuPlan.

States are plain float arrays whose last axis follows these index enums, so that a batch
of anything (proposals, agents, time) is one array and one vectorised operation.
"""

from __future__ import annotations

from enum import IntEnum

DT = 0.1  # [s] nuPlan's simulation and log step
NUM_HISTORY_STEPS = 20  # 2 s of past states; with the present a history buffer holds 21
NUM_ITERATIONS = 150  # 15 s scenario; the planner is called NUM_ITERATIONS - 1 times
NUM_FUTURE_STEPS = 80  # 8 s planning / prediction horizon


class EgoIndex(IntEnum):
    """Last axis of an ego state array ``[..., EgoIndex.SIZE]``.

    Pose is the rear axle in the world frame; velocity and acceleration are in the ego's
    body frame at the rear axle (nuPlan's ``rear_axle_velocity_2d`` / ``rear_axle_acceleration_2d``).
    """

    X = 0
    Y = 1
    HEADING = 2
    VX = 3  # longitudinal velocity [m/s]
    VY = 4  # lateral velocity [m/s]
    AX = 5  # longitudinal acceleration [m/s^2]
    AY = 6  # lateral acceleration [m/s^2]
    STEERING = 7  # front tyre steering angle [rad]
    STEERING_RATE = 8  # [rad/s]
    SIZE = 9


class AgentIndex(IntEnum):
    """Last axis of an agent state array ``[..., AgentIndex.SIZE]``.

    Pose is the box centre in the world frame; velocity is in the world frame (as nuPlan's
    ``Agent.velocity``).
    """

    X = 0
    Y = 1
    HEADING = 2
    VX = 3
    VY = 4
    SIZE = 5


class AgentType(IntEnum):
    """Agent categories, numbered as nuPlan's ``TrackedObjectType`` where they overlap."""

    VEHICLE = 0
    PEDESTRIAN = 1
    BICYCLE = 2
    STATIC = 3  # cones, barriers, generic static objects, parked cars tagged static
    EGO = 7


class TrafficLightStatus(IntEnum):
    """Traffic light status, numbered as nuPlan's ``TrafficLightStatusType``."""

    GREEN = 0
    YELLOW = 1
    RED = 2
    UNKNOWN = 3
