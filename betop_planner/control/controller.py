"""Ego controllers of the simulator and the batched closed-loop forecast of PDM.

- :class:`TwoStageController` is nuPlan's default ``two_stage_controller``: each step the LQR
  tracker turns (current state, planned trajectory) into (acceleration, steering rate), and the
  kinematic bicycle advances the state by one step with those commands.
- :class:`PerfectTrackingController` is nuPlan's ``perfect_tracking_controller``: the ego jumps
  onto the trajectory's state one step later.
- :func:`rollout_lqr_bicycle` runs the two stages closed loop over many steps for a batch of
  references at once (PDM's proposal simulation).
"""

from __future__ import annotations

import numpy as np

from betop_planner.common.kinematic_bicycle import BicycleParameters, BicycleState, bicycle_step, propagate_bicycle
from betop_planner.common.lqr import (
    LQRParameters,
    check_states,
    fit_reference_profiles,
    lqr_step,
    track_profiles,
    tracking_targets,
)
from betop_planner.common.state import DT, EgoIndex
from betop_planner.common.vehicle import PACIFICA, VehicleParameters
from betop_planner.trajectory import Trajectory, TrajectoryError

# nuPlan's perfect tracking refuses trajectories this fast: they point at a broken planner.
MAX_TRACKED_SPEED = 50.0  # [m/s]
# [s] times this close outside a trajectory count as on it: scenario times accumulate float error
# and the simulator accepts plans that start within a millisecond of the present
_TIME_TOLERANCE_S = 1e-3


def _check_step_inputs(ego_state: np.ndarray, trajectory: Trajectory, time_s: float, dt: float) -> np.ndarray:
    ego_state = np.asarray(ego_state, dtype=np.float64)
    if ego_state.shape != (EgoIndex.SIZE,):
        raise ValueError(f"ego_state must be [{int(EgoIndex.SIZE)}], got {ego_state.shape}")
    if not np.isfinite(ego_state).all():
        bad = np.nonzero(~np.isfinite(ego_state))[0].tolist()
        raise ValueError(f"ego_state holds non-finite values at indices {bad}")
    if not (np.isfinite(dt) and dt > 0.0):
        raise ValueError(f"dt must be a positive number of seconds, got {dt}")
    # shape, length, finiteness and step of the plan; the horizon is the simulator's concern
    trajectory.validate(min_horizon_s=0.0)
    start, end = trajectory.start_time_s, trajectory.start_time_s + trajectory.duration_s
    if not (start - _TIME_TOLERANCE_S <= time_s <= end + _TIME_TOLERANCE_S):
        raise TrajectoryError(f"time {time_s:.3f} s lies outside the trajectory ({start:.3f}..{end:.3f} s)")
    return ego_state


class TwoStageController:
    """nuPlan's two-stage controller: LQR tracker, then kinematic bicycle motion model.

    :param vehicle: vehicle geometry (wheel base).
    :param lqr: tracker tuning.
    :param bicycle: motion model delays and steering limit.
    """

    def __init__(
        self,
        vehicle: VehicleParameters = PACIFICA,
        lqr: LQRParameters = LQRParameters(),
        bicycle: BicycleParameters = BicycleParameters(),
    ) -> None:
        self.vehicle = vehicle
        self.lqr = lqr
        self.bicycle = bicycle

    def step(self, ego_state: np.ndarray, trajectory: Trajectory, time_s: float, dt: float = DT) -> np.ndarray:
        """Advance the ego by one step tracking a planned trajectory.

        As nuPlan's tracker, the reference fit covers the whole trajectory (from its start),
        and the errors are taken against the trajectory's state at ``time_s``.

        :param ego_state: [EgoIndex.SIZE] current ego state.
        :param trajectory: the planner's trajectory (covering ``time_s``).
        :param time_s: [s] current scenario time.
        :param dt: [s] step to the next iteration.
        :return: [EgoIndex.SIZE] ego state at ``time_s + dt``.
        """
        ego_state = _check_step_inputs(ego_state, trajectory, time_s, dt)
        profiles = fit_reference_profiles(trajectory.states[None, :, :3], trajectory.dt, self.lqr)
        elapsed = float(np.clip(time_s - trajectory.start_time_s, 0.0, profiles.duration_s))  # [s] into the plan
        commands = track_profiles(ego_state[None], profiles, elapsed, self.lqr, self.vehicle)
        return propagate_bicycle(ego_state[None], commands, dt, self.vehicle, self.bicycle)[0]


class PerfectTrackingController:
    """nuPlan's perfect tracking: the ego takes the trajectory's state one step later."""

    def step(self, ego_state: np.ndarray, trajectory: Trajectory, time_s: float, dt: float = DT) -> np.ndarray:
        """Jump onto the trajectory.

        :param ego_state: [EgoIndex.SIZE] current ego state (checked, otherwise unused).
        :param trajectory: the planner's trajectory (covering ``time_s + dt``).
        :param time_s: [s] current scenario time.
        :param dt: [s] step to the next iteration.
        :return: [EgoIndex.SIZE] the trajectory's state at ``time_s + dt``.
        """
        _check_step_inputs(ego_state, trajectory, time_s + dt, dt)
        state = trajectory.state_at(time_s + dt)
        speed = float(np.hypot(state[EgoIndex.VX], state[EgoIndex.VY]))
        if speed >= MAX_TRACKED_SPEED:
            raise TrajectoryError(f"trajectory speed {speed:.1f} m/s at {time_s + dt:.2f} s is implausibly high")
        return state


def rollout_lqr_bicycle(
    initial_states: np.ndarray,
    reference_poses: np.ndarray,
    reference_dt: float,
    num_steps: int,
    dt: float = DT,
    vehicle: VehicleParameters = PACIFICA,
    lqr: LQRParameters = LQRParameters(),
    bicycle: BicycleParameters = BicycleParameters(),
) -> np.ndarray:
    """Closed-loop forecast of the two-stage controller for a batch of references.

    Each reference is fitted once; at step k the tracker takes its errors against the reference
    at time ``k * dt`` and looks one horizon ahead from there, exactly as nuPlan's tracker does
    when it is handed the same trajectory at successive times. Steps past the reference's end
    hold its last values.

    :param initial_states: [B, EgoIndex.SIZE] states at time 0.
    :param reference_poses: [B, R, 3] (x, y, heading) at ``reference_dt``, time 0 = now.
    :param reference_dt: [s] step of the references.
    :param num_steps: number of steps to simulate (>= 0).
    :param dt: [s] simulation step.
    :param vehicle: vehicle geometry.
    :param lqr: tracker tuning.
    :param bicycle: motion model delays and steering limit.
    :return: [B, num_steps + 1, EgoIndex.SIZE] states, the initial ones first.
    """
    if int(num_steps) != num_steps or num_steps < 0:
        raise ValueError(f"num_steps must be a non-negative integer, got {num_steps}")
    if not (np.isfinite(dt) and dt > 0.0):
        raise ValueError(f"dt must be a positive number of seconds, got {dt}")
    num_steps = int(num_steps)
    profiles = fit_reference_profiles(reference_poses, reference_dt, lqr)
    states = check_states(initial_states, profiles.poses.shape[0])
    if num_steps == 0:
        return states[:, None].copy()
    # every step's reference targets at once: only the state-dependent part stays in the loop
    times = np.minimum(dt * np.arange(num_steps), profiles.duration_s)  # [K]
    targets = tracking_targets(profiles, times, lqr, vehicle)
    state = BicycleState.from_array(states)
    columns = np.empty((len(BicycleState._fields), num_steps, states.shape[0]))  # [7, K, B]
    for k in range(num_steps):
        accel, steering_rate = lqr_step(state, targets, k, lqr)
        state = bicycle_step(state, accel, steering_rate, float(dt), vehicle.wheel_base, bicycle, out=BicycleState(*columns[:, k]))
    out = np.empty((states.shape[0], num_steps + 1, EgoIndex.SIZE))  # [B, K + 1, 9]
    out[:, 0] = states
    BicycleState(*columns.transpose(0, 2, 1)).write(out[:, 1:])
    return out
