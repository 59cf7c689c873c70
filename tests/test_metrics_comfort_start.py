"""The first metric sample's yaw acceleration: a backward difference against the state before it.

nuPlan's initial ego state of a synthetic scenario carries the yaw rate of its steering and the
yaw acceleration against the log state before iteration 0 (``betop_planner.nuplan.world.scenario``);
the core's comfort metric uses the same, so a run whose first simulated step turns the wheels is
judged alike by both (it used to repeat the second sample's value, which nuPlan cannot know).
"""

from __future__ import annotations

import numpy as np

from betop_planner.common.state import EgoIndex
from betop_planner.common.vehicle import PACIFICA
from betop_planner.metrics.comfort import comfort_signals
from betop_planner.metrics.samples import center_acceleration, ego_yaw_rate_and_accel, timestamps_us


def _states(steering: np.ndarray, speed: float = 10.0) -> np.ndarray:
    """:return: [S, EgoIndex.SIZE] rows at constant speed with the given steering angles."""
    states = np.zeros((len(steering), int(EgoIndex.SIZE)))
    states[:, EgoIndex.VX] = speed
    states[:, EgoIndex.STEERING] = steering
    return states


def test_first_yaw_acceleration_is_the_backward_difference_to_the_previous_state() -> None:
    """Straight before, turning from the second sample: alpha_0 = 0 with the previous state (the
    wheels were straight), the second sample's jump without it."""
    states = _states(np.array([0.0, 0.05, 0.05, 0.05]))
    before = _states(np.array([0.0]))[0]
    with_prev = ego_yaw_rate_and_accel(states, 0.1, PACIFICA, before)
    without = ego_yaw_rate_and_accel(states, 0.1, PACIFICA)
    jump = 10.0 * np.tan(0.05) / PACIFICA.wheel_base / 0.1
    assert with_prev[0, 1] == 0.0
    np.testing.assert_allclose(with_prev[1:, 1], [jump, 0.0, 0.0])
    np.testing.assert_allclose(without[0, 1], jump)
    # a turn already under way before the first sample: alpha_0 measures the change since then
    turning = ego_yaw_rate_and_accel(_states(np.array([0.05, 0.05])), 0.1, PACIFICA, _states(np.array([0.04]))[0])
    expected = 10.0 * (np.tan(0.05) - np.tan(0.04)) / PACIFICA.wheel_base / 0.1
    np.testing.assert_allclose(turning[0, 1], expected)
    # it reaches the centre acceleration and the comfort signals
    shift = center_acceleration(states, 0.1, PACIFICA, before)[0, 0] - center_acceleration(states, 0.1)[0, 0]
    np.testing.assert_allclose(shift, -PACIFICA.rear_axle_to_center * jump)
    sig_prev = comfort_signals(states, timestamps_us(4, 0.1), 0.1, previous_state=before)
    sig = comfort_signals(states, timestamps_us(4, 0.1), 0.1)
    assert not np.allclose(sig_prev["ego_lon_acceleration"], sig["ego_lon_acceleration"])
