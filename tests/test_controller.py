"""Tests of the kinematic bicycle, the LQR tracker and the two-stage controller."""

from __future__ import annotations

import numpy as np
import pytest

from betop_planner.common.kinematic_bicycle import BicycleParameters, propagate_bicycle
from betop_planner.common.lqr import (
    LQRParameters,
    fit_curvature_profile,
    fit_reference_profiles,
    fit_velocity_profile,
    horizon_model,
    horizon_weights,
    lateral_horizon_model,
    lqr_commands,
    speed_monomials,
    speed_monomials_in_ego_speed,
)
from betop_planner.common.state import EgoIndex
from betop_planner.common.vehicle import PACIFICA
from betop_planner.control.controller import (
    PerfectTrackingController,
    TwoStageController,
    rollout_lqr_bicycle,
)
from betop_planner.trajectory import Trajectory, TrajectoryError

DT = 0.1
WHEEL_BASE = PACIFICA.wheel_base


def ego(x=0.0, y=0.0, heading=0.0, speed=0.0, steering=0.0, accel=0.0) -> np.ndarray:
    state = np.zeros(EgoIndex.SIZE)
    state[EgoIndex.X], state[EgoIndex.Y], state[EgoIndex.HEADING] = x, y, heading
    state[EgoIndex.VX], state[EgoIndex.STEERING], state[EgoIndex.AX] = speed, steering, accel
    return state


def straight(speed: float, duration: float, dt: float = DT, y: float = 0.0) -> np.ndarray:
    t = np.arange(int(round(duration / dt)) + 1) * dt
    return np.stack([speed * t, np.full_like(t, y), np.zeros_like(t)], -1)  # [T, 3]


def circle(radius: float, speed: float, duration: float, dt: float = DT) -> np.ndarray:
    # counter-clockwise circle through the origin heading +x, centre (0, radius)
    theta = speed * np.arange(int(round(duration / dt)) + 1) * dt / radius
    return np.stack([radius * np.sin(theta), radius - radius * np.cos(theta), theta], -1)


def random_references(rng: np.random.Generator, batch: int, steps: int) -> np.ndarray:
    # smooth curvy references with varying speed, some standing still
    t = np.arange(steps + 1) * DT
    out = np.zeros((batch, steps + 1, 3))
    for b in range(batch):
        speed = max(0.0, rng.uniform(0.0, 12.0)) + rng.uniform(-2, 2) * np.sin(rng.uniform(0.2, 1.0) * t)
        speed = np.clip(speed, 0.0, None)
        yaw_rate = rng.uniform(-0.3, 0.3) * np.sin(rng.uniform(0.1, 0.8) * t)
        heading = rng.uniform(-np.pi, np.pi) + np.concatenate([[0.0], np.cumsum(yaw_rate[:-1] * DT)])
        out[b, :, 2] = (heading + np.pi) % (2 * np.pi) - np.pi
        out[b, 1:, 0] = np.cumsum(DT * speed[:-1] * np.cos(heading[:-1]))
        out[b, 1:, 1] = np.cumsum(DT * speed[:-1] * np.sin(heading[:-1]))
    return out


# ---------------------------------------------------------------------------------------------
# Kinematic bicycle
# ---------------------------------------------------------------------------------------------


def test_bicycle_forward_euler_step_known_answer():
    steering = 0.1
    state = ego(x=1.0, y=2.0, heading=0.5, speed=10.0, steering=steering)
    out = propagate_bicycle(state[None], np.array([[0.0, 0.0]]), DT)[0]
    # pose advances with the current speed, heading and steering
    assert out[EgoIndex.X] == pytest.approx(1.0 + DT * 10.0 * np.cos(0.5))
    assert out[EgoIndex.Y] == pytest.approx(2.0 + DT * 10.0 * np.sin(0.5))
    assert out[EgoIndex.HEADING] == pytest.approx(0.5 + DT * 10.0 * np.tan(steering) / WHEEL_BASE)
    assert out[EgoIndex.VX] == pytest.approx(10.0)
    assert out[EgoIndex.VY] == 0.0 and out[EgoIndex.AY] == 0.0
    assert out[EgoIndex.STEERING] == pytest.approx(steering)


def test_bicycle_wraps_heading():
    state = ego(heading=np.pi - 0.01, speed=10.0, steering=0.3)
    out = propagate_bicycle(state[None], np.zeros((1, 2)), DT)[0]
    assert -np.pi <= out[EgoIndex.HEADING] < -np.pi + 0.5


def test_acceleration_lag_reaches_63_percent_after_one_time_constant():
    params = BicycleParameters()
    dt = params.accel_time_constant / 200.0
    states = ego(speed=5.0)[None]
    for _ in range(200):
        states = propagate_bicycle(states, np.array([[1.0, 0.0]]), dt, params=params)
    assert states[0, EgoIndex.AX] == pytest.approx(1.0 - np.exp(-1.0), abs=0.01)
    # at nuPlan's 0.1 s step the backward-Euler lag moves dt / (dt + tau) = 1/3 of the way
    one = propagate_bicycle(ego(speed=5.0)[None], np.array([[1.0, 0.0]]), DT, params=params)[0]
    assert one[EgoIndex.AX] == pytest.approx(DT / (DT + params.accel_time_constant))
    assert one[EgoIndex.VX] == pytest.approx(5.0 + DT * one[EgoIndex.AX])


def test_steering_lag_scales_the_commanded_rate():
    params = BicycleParameters()
    out = propagate_bicycle(ego(speed=5.0)[None], np.array([[0.0, 0.2]]), DT, params=params)[0]
    gain = DT / (DT + params.steering_angle_time_constant)
    assert out[EgoIndex.STEERING_RATE] == pytest.approx(gain * 0.2)
    assert out[EgoIndex.STEERING] == pytest.approx(gain * 0.2 * DT)


def test_steering_angle_is_clipped():
    params = BicycleParameters()
    state = ego(speed=5.0, steering=params.max_steering_angle - 0.01)
    out = propagate_bicycle(state[None], np.array([[0.0, 5.0]]), DT, params=params)[0]
    assert out[EgoIndex.STEERING] == pytest.approx(params.max_steering_angle)


def test_bicycle_rejects_bad_inputs():
    with pytest.raises(ValueError, match="states"):
        propagate_bicycle(np.zeros((2, 8)), np.zeros((2, 2)), DT)
    with pytest.raises(ValueError, match="commands"):
        propagate_bicycle(np.zeros((2, 9)), np.zeros((3, 2)), DT)
    with pytest.raises(ValueError, match="commands"):
        propagate_bicycle(np.zeros((1, 9)), np.array([[np.nan, 0.0]]), DT)
    with pytest.raises(ValueError, match="dt"):
        propagate_bicycle(np.zeros((1, 9)), np.zeros((1, 2)), 0.0)
    with pytest.raises(ValueError, match="max_steering_angle"):
        BicycleParameters(max_steering_angle=2.0)


# ---------------------------------------------------------------------------------------------
# Reference fit and LQR internals against nuPlan's formulation written out directly
# ---------------------------------------------------------------------------------------------


def _velocity_fit_over_initial_value_and_accelerations(poses: np.ndarray, dt: float, penalty: float) -> np.ndarray:
    # nuPlan's statement: unknowns (v_0, a_0 .. a_{M-2}), displacement rows, jerk regularisation
    displacement = np.diff(poses[:, :2], axis=0)
    heading = poses[:-1, 2]
    num = len(displacement)
    a = np.zeros((2 * num, num))
    for k in range(num):
        unit = np.array([np.cos(heading[k]), np.sin(heading[k])])
        a[2 * k : 2 * k + 2, 0] = unit * dt
        a[2 * k : 2 * k + 2, 1 : 1 + k] = unit[:, None] * dt**2
    jerk = np.hstack([np.zeros((num - 2, 1)), np.diff(np.eye(num - 1), axis=0)])
    x = np.linalg.pinv(a.T @ a + penalty * jerk.T @ jerk) @ a.T @ displacement.ravel()
    return x[0] + np.concatenate([[0.0], np.cumsum(x[1:] * dt)])


def _curvature_fit_over_initial_value_and_rates(poses, velocity, dt, penalty, initial_penalty=1e-10):
    change = np.diff(poses[:, 2])
    change = (change + np.pi) % (2 * np.pi) - np.pi
    a = np.tri(len(change))
    a[:, 0] = velocity * dt
    a[1:, 1:] *= velocity[1:, None] * dt**2
    q = penalty * np.eye(len(change))
    q[0, 0] = initial_penalty
    x = np.linalg.pinv(a.T @ a + q) @ a.T @ change
    return x[0] + np.concatenate([[0.0], np.cumsum(x[1:] * dt)])


def test_reference_fit_matches_nuplans_least_squares():
    rng = np.random.default_rng(3)
    poses = random_references(rng, 4, 40)
    poses[3, :, :2] = poses[3, :1, :2]  # one standing still
    velocity = fit_velocity_profile(poses, DT, 1e-4)
    curvature = fit_curvature_profile(poses, velocity, DT, 1e-2)
    for b in range(len(poses)):
        expected_v = _velocity_fit_over_initial_value_and_accelerations(poses[b], DT, 1e-4)
        expected_k = _curvature_fit_over_initial_value_and_rates(poses[b], expected_v, DT, 1e-2)
        np.testing.assert_allclose(velocity[b], expected_v, atol=1e-8)
        np.testing.assert_allclose(curvature[b], expected_k, atol=1e-8)


def test_fit_recovers_constant_speed_and_curvature():
    poses = circle(radius=25.0, speed=6.0, duration=8.0)[None]
    profiles = fit_reference_profiles(poses, DT)
    # the samples form a polygon inscribed in the circle: each chord, projected on the heading at
    # its start, is the distance the fit explains; the turn per chord over it is the curvature
    turn = 6.0 * DT / 25.0
    along = 2 * 25.0 * np.sin(turn / 2.0) * np.cos(turn / 2.0)
    np.testing.assert_allclose(profiles.velocity, along / DT, rtol=1e-9)
    np.testing.assert_allclose(profiles.curvature[0, 5:-5], turn / along, rtol=1e-4)


def test_closed_form_lateral_model_matches_step_by_step_composition():
    rng = np.random.default_rng(0)
    params = LQRParameters()
    horizon, dt = params.tracking_horizon, params.discretization_time
    v0 = rng.uniform(0.0, 15.0, 6)
    accel = rng.uniform(-4.0, 3.0, 6)
    curvature = rng.uniform(-0.1, 0.1, (6, horizon))
    moments = curvature @ horizon_weights(horizon).T
    model, drift = lateral_horizon_model(speed_monomials(v0, accel, dt), moments, horizon_model(params, WHEEL_BASE))
    for i in range(6):
        a_mat, b_vec, g_vec = np.eye(3), np.zeros(3), np.zeros(3)
        for j in range(horizon):
            speed = v0[i] + accel[i] * dt * j
            step = np.eye(3)
            step[0, 1] = speed * dt
            step[1, 2] = speed * dt / WHEEL_BASE
            a_mat = step @ a_mat
            b_vec = step @ b_vec + np.array([0.0, 0.0, dt])
            g_vec = step @ g_vec + np.array([0.0, -speed * curvature[i, j] * dt, 0.0])
        expected = [a_mat[0, 1], a_mat[1, 2], a_mat[0, 2], b_vec[0], b_vec[1]]
        np.testing.assert_allclose(model[i, :5], expected, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(model[i, 5:], np.array(b_vec[:2]) * params.q_lateral[:2], rtol=1e-12)
        np.testing.assert_allclose(drift[i], g_vec[:2], rtol=1e-12, atol=1e-15)
        assert b_vec[2] == pytest.approx(horizon * dt)


def test_monomials_as_a_quadratic_in_ego_speed():
    params = LQRParameters()
    gain = 10.0 / 11.0  # H dt q / ((H dt)^2 q + r) with nuPlan's weights
    ref_velocity = np.array([0.0, 3.0, 12.5])
    coefficients = speed_monomials_in_ego_speed(ref_velocity, gain, params.discretization_time)  # [3, 3, 5]
    for v in (0.0, 2.0, 9.0):
        expected = speed_monomials(np.full(3, v), gain * (ref_velocity - v), params.discretization_time)
        evaluated = coefficients[0] + v * coefficients[1] + v * v * coefficients[2]
        np.testing.assert_allclose(evaluated, expected, atol=1e-12)


def _one_step_lqr_written_out(state, profiles_velocity, profiles_curvature, ref_pose, params):
    # nuPlan's track_trajectory for one item, with the horizon matrices composed step by step
    dt, horizon = params.discretization_time, params.tracking_horizon
    ref_velocity = profiles_velocity[min(horizon, len(profiles_velocity) - 1)]
    curvature = profiles_curvature[np.minimum(np.arange(horizon), len(profiles_curvature) - 1)]
    v0 = state[EgoIndex.VX]
    if ref_velocity <= params.stopping_velocity and v0 <= params.stopping_velocity:
        return params.stopping_proportional_gain * (ref_velocity - v0), 0.0
    reach = horizon * dt
    q_v, r_a = params.q_longitudinal[0], params.r_longitudinal[0]
    accel = -(reach * q_v * (v0 - ref_velocity)) / (reach * q_v * reach + r_a)
    dx, dy = state[0] - ref_pose[0], state[1] - ref_pose[1]
    x0 = np.array(
        [
            -dx * np.sin(ref_pose[2]) + dy * np.cos(ref_pose[2]),
            (state[2] - ref_pose[2] + np.pi) % (2 * np.pi) - np.pi,
            state[EgoIndex.STEERING],
        ]
    )
    a_mat, b_vec, g_vec = np.eye(3), np.zeros(3), np.zeros(3)
    for j in range(horizon):
        speed = v0 + accel * dt * j
        step = np.eye(3)
        step[0, 1] = speed * dt
        step[1, 2] = speed * dt / WHEEL_BASE
        a_mat, b_vec = step @ a_mat, step @ b_vec + np.array([0.0, 0.0, dt])
        g_vec = step @ g_vec + np.array([0.0, -speed * curvature[j] * dt, 0.0])
    error = a_mat @ x0 + g_vec
    error[1:] = (error[1:] + np.pi) % (2 * np.pi) - np.pi
    q = np.diag(params.q_lateral)
    rate = -(b_vec @ q @ error) / (b_vec @ q @ b_vec + params.r_lateral[0])
    return accel, rate


@pytest.mark.parametrize(
    "params",
    [LQRParameters(), LQRParameters(q_lateral=(2.0, 5.0, 0.5), r_lateral=(0.3,), q_longitudinal=(4.0,))],
    ids=["nuplan", "steering-weighted"],
)
def test_commands_match_the_one_step_lqr_written_out(params):
    rng = np.random.default_rng(5)
    references = random_references(rng, 8, 80)
    references[2, :, :2] = references[2, :1, :2]  # standing reference
    states = np.zeros((8, EgoIndex.SIZE))
    states[:, :3] = references[:, 0] + rng.normal(0.0, [0.8, 0.8, 0.2], (8, 3))
    states[:, EgoIndex.VX] = rng.uniform(0.0, 12.0, 8)
    states[2, EgoIndex.VX] = 0.15
    states[:, EgoIndex.STEERING] = rng.uniform(-0.3, 0.3, 8)
    commands = lqr_commands(states, references, DT, params)
    profiles = fit_reference_profiles(references, DT, params)
    for b in range(8):
        expected = _one_step_lqr_written_out(states[b], profiles.velocity[b], profiles.curvature[b], references[b, 0], params)
        np.testing.assert_allclose(commands[b], expected, rtol=1e-9, atol=1e-12)
    assert commands[2, 1] == 0.0  # the standing one took the stopping branch


def test_longitudinal_command_is_the_one_step_lqr_gain():
    # straight reference at 10 m/s, ego on it at 8 m/s: a = H dt q / ((H dt)^2 q + r) (v_ref - v)
    commands = lqr_commands(ego(speed=8.0)[None], straight(10.0, 8.0)[None], DT)
    assert commands[0, 0] == pytest.approx(10.0 / 11.0 * 2.0, rel=1e-9)
    assert commands[0, 1] == pytest.approx(0.0, abs=1e-12)


def test_stopping_controller_near_standstill():
    params = LQRParameters()
    standing = np.zeros((81, 3))
    commands = lqr_commands(ego(y=0.5, heading=0.2, speed=0.1)[None], standing[None], DT, params)
    # reference speed is zero: proportional braking, no steering despite the errors
    assert commands[0, 0] == pytest.approx(-params.stopping_proportional_gain * 0.1, abs=1e-9)
    assert commands[0, 1] == 0.0


def test_resampled_reference_gives_the_same_commands():
    fine = circle(radius=40.0, speed=7.0, duration=8.0, dt=0.1)
    coarse = fine[::5]  # 0.5 s steps; piecewise linear between them
    state = ego(y=0.3, speed=6.0)[None]
    fine_cmd = lqr_commands(state, fine[None], 0.1)
    coarse_cmd = lqr_commands(state, coarse[None], 0.5)
    np.testing.assert_allclose(coarse_cmd, fine_cmd, atol=0.02)


def test_lqr_rejects_bad_inputs():
    ref = straight(5.0, 2.0)[None]
    with pytest.raises(ValueError, match="reference_poses"):
        lqr_commands(np.zeros((1, 9)), ref[..., :2], DT)
    with pytest.raises(ValueError, match="states"):
        lqr_commands(np.zeros((2, 9)), ref, DT)
    bad = ref.copy()
    bad[0, 7, 1] = np.inf
    with pytest.raises(ValueError, match=r"non-finite.*\(0, 7\)"):
        lqr_commands(np.zeros((1, 9)), bad, DT)
    with pytest.raises(ValueError, match="reference_dt"):
        lqr_commands(np.zeros((1, 9)), ref, -0.1)
    with pytest.raises(ValueError, match="covers"):
        lqr_commands(np.zeros((1, 9)), ref[:, :1], DT)
    state = np.zeros((1, 9))
    state[0, EgoIndex.VX] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        lqr_commands(state, ref, DT)
    with pytest.raises(ValueError, match="r_lateral"):
        LQRParameters(r_lateral=(0.0,))
    with pytest.raises(ValueError, match="q_lateral"):
        LQRParameters(q_lateral=(1.0, 1.0))
    with pytest.raises(ValueError, match="tracking_horizon"):
        LQRParameters(tracking_horizon=1)


# ---------------------------------------------------------------------------------------------
# Closed loop
# ---------------------------------------------------------------------------------------------


def test_straight_constant_speed_is_tracked_exactly_by_the_two_stage_controller():
    trajectory = Trajectory(states=np.pad(straight(10.0, 15.0), ((0, 0), (0, 6))), start_time_s=0.0)
    controller = TwoStageController()
    state = ego(speed=10.0)
    for k in range(60):
        state = controller.step(state, trajectory, time_s=k * DT)
    assert state[EgoIndex.X] == pytest.approx(60 * DT * 10.0, abs=1e-6)
    assert abs(state[EgoIndex.Y]) < 1e-9 and abs(state[EgoIndex.HEADING]) < 1e-9
    assert state[EgoIndex.VX] == pytest.approx(10.0, abs=1e-9)


def test_lateral_offset_converges():
    out = rollout_lqr_bicycle(ego(y=1.0, speed=10.0)[None], straight(10.0, 15.0)[None], DT, 150)
    lateral = out[0, :, EgoIndex.Y]
    assert np.abs(lateral[30:]).max() < 0.3  # after 3 s the overshoot is small
    assert np.abs(lateral[120:]).max() < 0.03  # and it dies out
    assert np.abs(out[0, :, EgoIndex.STEERING]).max() < 0.1


def test_circle_is_followed_with_bounded_lateral_error():
    radius, speed = 30.0, 8.0
    start = ego(speed=speed, steering=np.arctan(WHEEL_BASE / radius))
    out = rollout_lqr_bicycle(start[None], circle(radius, speed, 20.0)[None], DT, 200)
    radial_error = np.hypot(out[0, :, 0], out[0, :, 1] - radius) - radius
    assert np.abs(radial_error).max() < 0.3
    # still on pace with the reference (not left behind or ahead by more than a metre)
    arc = radius * np.arctan2(out[0, -1, 0], radius - out[0, -1, 1]) % (2 * np.pi * radius)
    assert arc == pytest.approx(speed * 20.0, abs=1.5)


def test_replanned_circle_in_simulator_pattern():
    # each step the "planner" hands a fresh trajectory starting now, as in nuPlan's simulation
    radius, speed = 20.0, 6.0
    controller = TwoStageController()
    state = ego(speed=speed, steering=np.arctan(WHEEL_BASE / radius))
    reference = circle(radius, speed, 30.0)
    for k in range(100):
        plan = np.pad(reference[k : k + 81], ((0, 0), (0, 6)))
        state = controller.step(state, Trajectory(states=plan, start_time_s=k * DT), time_s=k * DT)
    assert abs(np.hypot(state[0], state[1] - radius) - radius) < 0.3


def test_stop_reference_stops_without_reversing():
    v0, decel = 8.0, 2.0
    t = np.arange(201) * DT
    station = np.where(t < v0 / decel, v0 * t - 0.5 * decel * t**2, v0**2 / (2 * decel))
    reference = np.stack([station, np.zeros_like(t), np.zeros_like(t)], -1)
    out = rollout_lqr_bicycle(ego(speed=v0)[None], reference[None], DT, 200)
    speed, x = out[0, :, EgoIndex.VX], out[0, :, EgoIndex.X]
    assert speed[-1] < 0.02
    assert speed.min() >= 0.0
    assert np.all(np.diff(x) >= -1e-12)
    assert x[-1] < station[-1] + 3.0  # nuPlan's tracker creeps past the stop point, but not far


def test_steering_stays_within_max_on_a_too_tight_circle():
    params = BicycleParameters()
    out = rollout_lqr_bicycle(ego(speed=3.0)[None], circle(1.5, 3.0, 10.0)[None], DT, 100, bicycle=params)
    steering = out[0, :, EgoIndex.STEERING]
    assert np.abs(steering).max() <= params.max_steering_angle + 1e-12
    assert np.isclose(np.abs(steering).max(), params.max_steering_angle)  # it does saturate


def test_batched_rollout_equals_per_item_rollouts():
    rng = np.random.default_rng(7)
    references = random_references(rng, 6, 80)
    starts = np.zeros((6, EgoIndex.SIZE))
    starts[:, :3] = references[:, 0] + rng.normal(0.0, [0.5, 0.5, 0.05], (6, 3))
    starts[:, EgoIndex.VX] = rng.uniform(0.0, 10.0, 6)
    starts[1, EgoIndex.VX] = 0.1  # one starts in the stopping regime
    references[1, :, :2] = references[1, :1, :2]
    batched = rollout_lqr_bicycle(starts, references, DT, 40)
    assert batched.shape == (6, 41, EgoIndex.SIZE)
    for b in range(6):
        single = rollout_lqr_bicycle(starts[b : b + 1], references[b : b + 1], DT, 40)
        np.testing.assert_allclose(batched[b], single[0], rtol=1e-12, atol=1e-12)
    commands = lqr_commands(starts, references, DT)
    for b in range(6):
        single = lqr_commands(starts[b : b + 1], references[b : b + 1], DT)
        np.testing.assert_allclose(commands[b], single[0], atol=1e-12)


def test_rollout_matches_repeated_two_stage_steps_on_one_trajectory():
    rng = np.random.default_rng(11)
    reference = random_references(rng, 1, 80)
    start = ego(*reference[0, 0], speed=6.0)
    out = rollout_lqr_bicycle(start[None], reference, DT, 30)
    trajectory = Trajectory(states=np.pad(reference[0], ((0, 0), (0, 6))), start_time_s=2.0)
    controller = TwoStageController()
    state = start
    for k in range(30):
        state = controller.step(state, trajectory, time_s=2.0 + k * DT)
        np.testing.assert_allclose(state, out[0, k + 1], atol=1e-10)


def test_rollout_rejects_bad_inputs():
    ref = straight(5.0, 4.0)[None]
    with pytest.raises(ValueError, match="num_steps"):
        rollout_lqr_bicycle(np.zeros((1, 9)), ref, DT, -1)
    with pytest.raises(ValueError, match="states"):
        rollout_lqr_bicycle(np.zeros((3, 9)), ref, DT, 5)
    with pytest.raises(ValueError, match="reference_poses"):
        rollout_lqr_bicycle(np.zeros((1, 9)), np.full((1, 41, 3), np.nan), DT, 5)
    assert rollout_lqr_bicycle(np.zeros((1, 9)), ref, DT, 0).shape == (1, 1, EgoIndex.SIZE)


def test_controllers_reject_bad_trajectories_and_times():
    good = Trajectory(states=np.pad(straight(5.0, 8.0), ((0, 0), (0, 6))), start_time_s=1.0)
    controller = TwoStageController()
    with pytest.raises(TrajectoryError, match="outside"):
        controller.step(ego(), good, time_s=0.5)
    broken = Trajectory(states=good.states.copy(), start_time_s=1.0)
    broken.states[4, 0] = np.nan
    with pytest.raises(TrajectoryError, match="non-finite"):
        controller.step(ego(), broken, time_s=1.0)
    with pytest.raises(ValueError, match="ego_state"):
        controller.step(np.zeros(8), good, time_s=1.0)
    with pytest.raises(TrajectoryError, match="outside"):
        PerfectTrackingController().step(ego(), good, time_s=9.0)


def test_perfect_tracking_jumps_onto_the_trajectory():
    states = np.pad(straight(5.0, 8.0), ((0, 0), (0, 6)))
    states[:, EgoIndex.VX] = 5.0
    trajectory = Trajectory(states=states, start_time_s=3.0)
    out = PerfectTrackingController().step(ego(y=2.0), trajectory, time_s=3.25)
    np.testing.assert_allclose(out, trajectory.state_at(3.35))
    assert out[EgoIndex.X] == pytest.approx(5.0 * 0.35)
    fast = Trajectory(states=states * np.array([1, 1, 1, 20, 1, 1, 1, 1, 1]), start_time_s=0.0)
    with pytest.raises(TrajectoryError, match="speed"):
        PerfectTrackingController().step(ego(), fast, time_s=0.0)
