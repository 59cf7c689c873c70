"""Simulator stepping, challenges, reactive agents and failure isolation, on a hand-built road."""

from __future__ import annotations

import numpy as np
import pytest
import sim_fixtures as sf

from betop_planner.common.state import AgentIndex, AgentType, EgoIndex, TrafficLightStatus
from betop_planner.common.vehicle import PACIFICA
from betop_planner.history import Challenge
from betop_planner.sim.agents import AgentPolicyError
from betop_planner.sim.engine import (
    EMERGENCY_DECELERATION,
    SimulationError,
    Simulator,
    SimulatorConfig,
    emergency_brake_trajectory,
)
from betop_planner.sim.idm_agents import IDMAgents, IDMAgentsConfig
from betop_planner.trajectory import Trajectory

H = sf.H


def run(log, planner, challenge=Challenge.CLOSED_LOOP_NONREACTIVE, controller=None):
    sim = Simulator(SimulatorConfig(challenge), controller=controller or sf.PerfectTrackingStub())
    return sim.run(log, planner)


@pytest.fixture(scope="module")
def log():
    return sf.make_log()


# ------------------------------------------------------------------ stepping


# the interactive closed loop re-drives synthetic scenarios only (this log is hand-made); its
# stepping is tested in tests/test_interactive_agents.py
@pytest.mark.parametrize("challenge", [c for c in Challenge if c != Challenge.CLOSED_LOOP_INTERACTIVE])
def test_stepping_counts_and_history_buffer(log, challenge):
    planner = sf.SpeedPlanner(8.0)
    history = run(log, planner, challenge)
    assert planner.calls == list(range(149))
    assert history.ego.shape == (150, EgoIndex.SIZE)
    assert history.agents.num_steps == 150 and history.agents.num_agents == log.agents.num_agents
    assert len(history.trajectories) == 149
    assert history.step_times_s.shape == (149,) and np.isfinite(history.step_times_s).all()
    assert set(planner.buffer_lengths) == {(21, 21)}
    assert history.failure is None and history.report["num_planner_calls"] == 149
    first = planner.first_scene
    np.testing.assert_array_equal(first.ego_history, log.ego[: H + 1])
    np.testing.assert_array_equal(first.agents.states[:, :H], log.agents.states[:, :H])
    np.testing.assert_array_equal(first.agents.valid[:, :H], log.agents.valid[:, :H])
    assert first.iteration == 0 and first.time_s == 0.0
    assert first.traffic_lights == {"c_r": TrafficLightStatus.GREEN, "c_l": TrafficLightStatus.GREEN}


def test_history_buffer_holds_the_simulated_past_not_the_log():
    log = sf.make_log(ego_speed=8.0)
    planner = sf.SpeedPlanner(3.0)
    planner.keep_scenes = True
    history = run(log, planner)
    for i in (1, 20, 21, 100, 148):
        scene = planner.scenes[i]
        assert scene.iteration == i and scene.time_s == pytest.approx(i * 0.1)
        past_start = i - H
        expected = np.concatenate([log.ego[i:H], history.ego[: i + 1]]) if past_start < 0 else history.ego[past_start : i + 1]
        np.testing.assert_array_equal(scene.ego_history, expected)
    # the first simulated step already differs from the log's 8 m/s
    assert planner.scenes[1].ego_state[EgoIndex.X] == pytest.approx(0.3)


def test_perfect_tracking_follows_a_constant_velocity_plan_exactly(log):
    history = run(log, sf.SpeedPlanner(6.0))
    t = np.arange(150) * 0.1
    np.testing.assert_allclose(history.ego[:, EgoIndex.X], 6.0 * t, atol=1e-9)
    np.testing.assert_allclose(history.ego[:, EgoIndex.Y], 0.0, atol=1e-12)
    np.testing.assert_allclose(history.ego[1:, EgoIndex.VX], 6.0)


def test_open_loop_ego_and_agents_replay_the_log_and_plans_are_recorded(log):
    history = run(log, sf.SpeedPlanner(0.0), Challenge.OPEN_LOOP)
    np.testing.assert_array_equal(history.ego, log.ego[H : H + 150])
    np.testing.assert_array_equal(history.ego, history.expert_ego)
    np.testing.assert_array_equal(history.agents.states, log.agents.states[:, H : H + 150])
    # the planner's (standing) plans are what is recorded, starting at each iteration's time
    for i, trajectory in enumerate(history.trajectories):
        assert trajectory.start_time_s == pytest.approx(i * 0.1)
        assert np.all(trajectory.states[:, EgoIndex.VX] == 0.0)
        assert trajectory.states[0, EgoIndex.X] == pytest.approx(log.ego[H + i, EgoIndex.X])


def test_nonreactive_agents_replay_the_log_while_ego_stops(log):
    history = run(log, sf.SpeedPlanner(0.0))
    np.testing.assert_array_equal(history.ego[:, EgoIndex.X], 0.0)
    np.testing.assert_array_equal(history.agents.states, log.agents.states[:, H : H + 150])
    np.testing.assert_array_equal(history.agents.valid, log.agents.valid[:, H : H + 150])
    late = list(log.agents.ids).index("late")
    assert not history.agents.valid[late, :30].any() and history.agents.valid[late, 30:].all()


def test_oracle_planner_gets_the_log_before_initialize_and_replays_it(log):
    planner = sf.OraclePlanner()
    history = run(log, planner)
    assert planner.events == ["log", "init"]
    np.testing.assert_allclose(history.ego, log.ego[H : H + 150], atol=1e-9)


def test_planners_see_read_only_buffers(log):
    class Vandal(sf.SpeedPlanner):
        def compute_planner_trajectory(self, current_input):
            current_input.scene.ego_history[-1, EgoIndex.X] = 1e6
            return super().compute_planner_trajectory(current_input)

    history = run(log, Vandal())
    assert "read-only" in history.failure
    assert np.abs(history.ego[:, EgoIndex.X]).max() < 1e3


# ------------------------------------------------------------------ reactive agents


def test_reactive_follower_stops_behind_a_stopped_ego_and_leaves_the_log():
    log = sf.make_log(agents=[sf.AgentSpec("follower", -40.0, 0.0, 8.0)])
    history = run(log, sf.SpeedPlanner(0.0), Challenge.CLOSED_LOOP_REACTIVE)
    follower = history.agents.states[0]
    assert history.agents.valid[0].all()
    ego_rear = history.ego[:, EgoIndex.X] - PACIFICA.rear_length
    front = follower[:, AgentIndex.X] + 4.5 / 2
    assert np.all(front < ego_rear), "the IDM follower must never reach ego"
    assert np.all(np.diff(follower[:, AgentIndex.X]) >= -1e-9)
    assert follower[-1, AgentIndex.VX] < 0.3
    # in the log the follower drives on through ego's position
    assert log.agents.states[0, H + 149, AgentIndex.X] > 50.0
    assert follower[-1, AgentIndex.X] < -2.0


def test_reactive_vehicle_stops_at_red_light_and_passes_on_green():
    stops = {}
    for light in (TrafficLightStatus.RED, TrafficLightStatus.GREEN):
        log = sf.make_log(agents=[sf.AgentSpec("car", 20.0, 0.0, 8.0)], light=light)
        history = run(log, sf.SpeedPlanner(0.0), Challenge.CLOSED_LOOP_REACTIVE)
        x = history.agents.states[0, :, AgentIndex.X]
        valid = history.agents.valid[0]
        stops[light] = (x[valid], history.agents.states[0, valid, AgentIndex.VX])
    x_red, v_red = stops[TrafficLightStatus.RED]
    assert np.all(x_red + 4.5 / 2 <= sf.STOP_LINE_X), "front bumper must stay behind the stop line"
    # a red light ends the path: nuPlan's paths end at their last lane's second-to-last centreline
    # point (10 m before the stop line on this road), and IDM stops about its min gap before that
    path_end = sf.STOP_LINE_X - 10.0
    assert path_end - 2.0 < x_red[-1] + 4.5 / 2 <= path_end and abs(v_red[-1]) < 0.05
    x_green, _ = stops[TrafficLightStatus.GREEN]
    assert x_green.max() > sf.CONNECTOR_END_X


def test_reactive_vehicle_obeys_the_stop_line_of_a_connector_planned_while_green():
    # the agent plans into the connector at once (40 m to go < 20 m + 15 m/s * 1.5 s), then it turns red
    light = np.full(sf.H + sf.I + sf.F, int(TrafficLightStatus.GREEN))
    light[H + 10 :] = int(TrafficLightStatus.RED)
    log = sf.make_log(agents=[sf.AgentSpec("car", 20.0, 0.0, 8.0)], light=light)
    history = run(log, sf.SpeedPlanner(0.0), Challenge.CLOSED_LOOP_REACTIVE)
    x = history.agents.states[0, :, AgentIndex.X]
    assert history.agents.valid[0].all()
    assert np.all(x + 4.5 / 2 <= sf.STOP_LINE_X)  # without the stop line it would drive on into the connector
    assert x[-1] > sf.STOP_LINE_X - 10.0 and history.agents.states[0, -1, AgentIndex.VX] < 0.3


def test_reactive_vehicles_follow_idm_to_the_lane_speed_limit(log):
    history = run(log, sf.SpeedPlanner(8.0), Challenge.CLOSED_LOOP_REACTIVE)
    lead = list(log.agents.ids).index("lead")
    speed = np.hypot(*history.agents.states[lead][history.agents.valid[lead]][:, [AgentIndex.VX, AgentIndex.VY]].T)
    assert speed[0] == pytest.approx(8.0)
    assert np.all(np.diff(speed) <= 1.0 * 0.1 + 1e-9)  # accel_max = 1 m/s^2
    assert np.all(speed <= 15.0 + 1e-9) and speed.max() > 10.0  # lane limit 15 m/s, not the logged 8


def test_reactive_open_loop_objects_replay_and_late_vehicles_never_appear(log):
    history = run(log, sf.SpeedPlanner(8.0), Challenge.CLOSED_LOOP_REACTIVE)
    ids = list(log.agents.ids)
    ped, late = ids.index("ped"), ids.index("late")
    np.testing.assert_array_equal(history.agents.states[ped], log.agents.states[ped, H : H + 150])
    assert not history.agents.valid[late].any()
    assert history.report["agents_report"]["num_idm_agents"] == 3


def test_reactive_drops_off_map_and_overlapping_vehicles_and_removes_far_ones():
    agents = [
        sf.AgentSpec("offroad", 10.0, -12.0, 0.0),
        sf.AgentSpec("inside_ego", 1.0, 0.0, 8.0),
        sf.AgentSpec("far", 150.0, sf.LANE_WIDTH, 0.0),
        sf.AgentSpec("near", 40.0, sf.LANE_WIDTH, 0.0),  # held by the red light, so it stays near
    ]
    log = sf.make_log(agents=agents, light=TrafficLightStatus.RED)
    history = run(log, sf.SpeedPlanner(0.0), Challenge.CLOSED_LOOP_REACTIVE)
    valid = history.agents.valid
    assert not valid[0].any() and not valid[1].any()
    assert valid[2, 0] and not valid[2, 1:].any()  # seen at iteration 0, then out of the 100 m radius
    assert valid[3].all()
    report = history.report["agents_report"]
    assert report["num_dropped_vehicles"] == 2 and report["num_removed_out_of_range"] == 1


def test_reactive_agents_snap_onto_their_lane_centreline():
    log = sf.make_log(agents=[sf.AgentSpec("offset", 30.0, 0.6, 5.0)])
    history = run(log, sf.SpeedPlanner(8.0), Challenge.CLOSED_LOOP_REACTIVE)
    np.testing.assert_allclose(history.agents.states[0, :, AgentIndex.Y], 0.0, atol=1e-9)


def test_idm_config_and_order_errors():
    with pytest.raises(AgentPolicyError, match="decel_max"):
        IDMAgentsConfig(decel_max=0.0)
    with pytest.raises(AgentPolicyError, match="VEHICLE"):
        IDMAgentsConfig(open_loop_types=(int(AgentType.VEHICLE),))
    with pytest.raises(AgentPolicyError, match="before initialize"):
        IDMAgents().propagate(0, np.zeros(EgoIndex.SIZE))


# ------------------------------------------------------------------ failures


FAILURES = {
    "raise": "planner raised RuntimeError: boom",
    "nan": "non-finite",
    "short": "covers 2.90 s",
    "empty": "0 states",
    "late_start": "starts at 1.000 s, the present is 0.500 s",
    "not_a_trajectory": "returned ndarray, not a Trajectory",
}


@pytest.mark.parametrize("mode", sorted(FAILURES))
def test_planner_failure_is_recorded_and_ego_brakes_to_a_stop(log, mode):
    planner = sf.FailingPlanner(mode, at_iteration=5, speed=8.0)
    history = run(log, planner)
    assert history.failure.startswith("iteration 5: ")
    assert FAILURES[mode] in history.failure
    assert history.report["failure_iteration"] == 5
    assert planner.calls == list(range(6))  # not called again after the failure
    assert history.report["num_planner_calls"] == 5
    assert np.isfinite(history.step_times_s[:5]).all() and np.isnan(history.step_times_s[5:]).all()
    assert len(history.trajectories) == 149
    for t in history.trajectories:
        t.validate()
    np.testing.assert_allclose(history.ego[:6, EgoIndex.X], 0.8 * np.arange(6), atol=1e-9)
    speed = history.ego[5:, EgoIndex.VX]
    assert np.all(np.diff(speed) <= 1e-12) and speed[-1] == 0.0
    assert np.all(np.diff(speed) >= -EMERGENCY_DECELERATION * 0.1 - 1e-9)
    assert np.all(np.diff(history.ego[5:, EgoIndex.X]) >= 0.0)
    np.testing.assert_array_equal(history.ego[:, EgoIndex.HEADING], 0.0)
    # stops where constant-deceleration kinematics say: v^2 / (2 a) beyond the failure point
    braking_distance = history.ego[-1, EgoIndex.X] - history.ego[5, EgoIndex.X]
    assert braking_distance == pytest.approx(8.0**2 / (2 * EMERGENCY_DECELERATION), abs=1e-6)


def test_initialization_failure_brakes_from_the_start(log):
    planner = sf.FailingPlanner("init")
    history = run(log, planner)
    assert history.failure == "iteration 0: planner initialization raised RuntimeError: cannot load weights"
    assert planner.calls == [] and history.report["num_planner_calls"] == 0
    assert history.ego[-1, EgoIndex.VX] == 0.0
    assert history.ego[-1, EgoIndex.X] == pytest.approx(8.0**2 / (2 * EMERGENCY_DECELERATION))


def test_open_loop_failure_keeps_replaying_the_log(log):
    history = run(log, sf.FailingPlanner("raise", at_iteration=3), Challenge.OPEN_LOOP)
    assert history.failure.startswith("iteration 3: planner raised")
    np.testing.assert_array_equal(history.ego, log.ego[H : H + 150])


def test_controller_that_cannot_track_is_a_failure(log):
    class Broken:
        def step(self, ego_state, trajectory, time_s, dt=0.1):
            if time_s > 0.95:
                raise ValueError("trajectory left behind")
            return trajectory.state_at(time_s + dt)

    history = run(log, sf.SpeedPlanner(8.0), controller=Broken())
    assert history.failure == "iteration 10: controller could not track the trajectory: ValueError: trajectory left behind"
    assert history.ego[-1, EgoIndex.VX] == 0.0


def test_requires_scenario_without_hook_is_a_failure(log):
    class NoHook(sf.SpeedPlanner):
        requires_scenario = True

    history = run(log, NoHook())
    assert "sets requires_scenario but has no initialize_with_log" in history.failure


def test_emergency_brake_trajectory_stops_at_the_kinematic_distance():
    state = np.zeros(EgoIndex.SIZE)
    state[EgoIndex.HEADING] = np.pi / 2
    state[EgoIndex.VX] = 10.0
    trajectory = emergency_brake_trajectory(state, 2.0, 80, deceleration=5.0)
    trajectory.validate()
    assert trajectory.start_time_s == 2.0
    assert trajectory.states[-1, EgoIndex.Y] == pytest.approx(10.0**2 / (2 * 5.0), abs=1e-6)
    np.testing.assert_allclose(trajectory.states[:, EgoIndex.X], 0.0, atol=1e-9)


def test_bad_inputs_raise_clear_errors(log):
    with pytest.raises(SimulationError, match="ScenarioLog"):
        Simulator(controller=sf.PerfectTrackingStub()).run("not a log", sf.SpeedPlanner())
    with pytest.raises(SimulationError, match="emergency_deceleration"):
        SimulatorConfig(emergency_deceleration=-1.0)
    with pytest.raises(ValueError, match="unknown challenge"):
        SimulatorConfig(challenge="closed_loop")
    assert SimulatorConfig(challenge="cls_r").challenge == Challenge.CLOSED_LOOP_REACTIVE


def test_trajectory_dt_other_than_the_step_is_tracked_by_interpolation(log):
    class Coarse(sf.SpeedPlanner):
        def compute_planner_trajectory(self, current_input):
            fine = super().compute_planner_trajectory(current_input)
            return Trajectory(fine.states[::5], fine.start_time_s, 0.5)

    history = run(log, Coarse(5.0))
    assert history.failure is None
    np.testing.assert_allclose(history.ego[:, EgoIndex.X], 0.5 * np.arange(150), atol=1e-9)


# ------------------------------------------------------------------ generated scenarios


@pytest.fixture(scope="module")
def generated_log():
    generator = pytest.importorskip("betop_planner.scenarios.generator")
    if not hasattr(generator, "generate"):
        pytest.skip("betop_planner.scenarios.generator has no generate(type, seed) yet")
    types = getattr(generator, "SCENARIO_TYPES", None) or ("cut_in",)
    return generator.generate(sorted(types)[0], 0)


@pytest.mark.slow
@pytest.mark.parametrize("challenge", list(Challenge))
def test_generated_scenarios_run_in_every_challenge(generated_log, challenge):
    from betop_planner.planners.baselines import ConstantVelocityPlanner

    log = generated_log
    history = run(log, ConstantVelocityPlanner(), challenge)
    assert history.failure is None
    assert history.ego.shape == (log.num_iterations, EgoIndex.SIZE)
    assert len(history.trajectories) == log.num_iterations - 1
    assert np.isfinite(history.ego).all()
    assert np.isfinite(history.agents.states[history.agents.valid]).all()
    if challenge in (Challenge.OPEN_LOOP, Challenge.CLOSED_LOOP_NONREACTIVE):  # the others' agents react to ego
        np.testing.assert_array_equal(history.agents.states, log.agents.states[:, H : H + log.num_iterations])


def test_default_controller_is_the_two_stage_controller_and_tracks_a_straight_plan(log):
    pytest.importorskip("betop_planner.control.controller")
    simulator = Simulator(SimulatorConfig(Challenge.CLOSED_LOOP_NONREACTIVE))
    history = simulator.run(log, sf.SpeedPlanner(8.0))
    assert type(simulator.controller).__name__ == "TwoStageController"
    assert history.failure is None
    # the log's ego already drives the plan's 8 m/s, so the tracker should stay on it
    np.testing.assert_allclose(history.ego[:, EgoIndex.X], 0.8 * np.arange(150), atol=0.5)
    np.testing.assert_allclose(history.ego[:, EgoIndex.Y], 0.0, atol=0.05)
