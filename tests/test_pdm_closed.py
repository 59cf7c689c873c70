"""PDM-Closed: pluggable motion model, emergency brake, bad input, registry."""

from __future__ import annotations

import numpy as np
import pytest
from metrics_fixtures import TOTAL_STEPS, constant_speed_ego, make_log, moving_track, straight_map, tracks

from betop_planner.common.state import NUM_HISTORY_STEPS, AgentType, EgoIndex
from betop_planner.maps.map_model import MapError
from betop_planner.planners.interface import PlannerInitialization, PlannerInput
from betop_planner.planners.pdm import AgentForecast, ConstantVelocityMotionModel, PDMClosedConfig, PDMClosedPlanner
from betop_planner.planners.registry import build_planner

DT = 0.1


def scene_with(agent_x: float, agent_speed: float, ego_speed: float = 10.0, agent_heading: float = 0.0, ego_y: float = 0.0):
    road = straight_map()
    ego = constant_speed_ego(50.0, ego_speed, y=ego_y, t0=NUM_HISTORY_STEPS)
    agent = moving_track(agent_x, 0.0, agent_speed, heading=agent_heading, num_steps=TOTAL_STEPS, t0=NUM_HISTORY_STEPS)
    log = make_log(road, ego, tracks([agent], [int(AgentType.VEHICLE)]))
    return log, log.scene_at(0)


def plan(planner, log, scene):
    planner.initialize(PlannerInitialization(log.map, log.route_roadblock_ids, log.mission_goal, log.scenario_id))
    return planner.compute_planner_trajectory(PlannerInput(0, scene))


class StopsNowModel:
    """Predicts every agent standing still where it is."""

    def predict(self, scene, horizon_steps, dt):
        fc = ConstantVelocityMotionModel().predict(scene, horizon_steps, dt)
        poses = np.repeat(fc.poses[:, :, :1], fc.poses.shape[2], axis=2)
        return AgentForecast(fc.ids, fc.types, fc.sizes, poses, fc.valid, dt, velocities=np.zeros(poses.shape[:-1] + (2,)))


class SameAsConstantVelocity:
    def predict(self, scene, horizon_steps, dt):
        return ConstantVelocityMotionModel().predict(scene, horizon_steps, dt)


def test_motion_model_changes_the_plan_only_where_predictions_differ():
    log, scene = scene_with(agent_x=80.0, agent_speed=12.0)  # 30 m ahead, driving away
    cfg = PDMClosedConfig(strict=True)
    cv = PDMClosedPlanner(cfg)
    traj_cv = plan(cv, log, scene)
    chosen_cv = cv.last_step.chosen
    same = PDMClosedPlanner(cfg, motion_model=SameAsConstantVelocity())
    np.testing.assert_array_equal(plan(same, log, scene).states, traj_cv.states)
    stop = PDMClosedPlanner(cfg, motion_model=StopsNowModel())
    traj_stop = plan(stop, log, scene)
    assert stop.last_step.chosen != chosen_cv
    # believing the car stops, ego plans to cover less distance and keeps behind its rear (77.75)
    dist = lambda tr: float(tr.states[-1, EgoIndex.X] - tr.states[0, EgoIndex.X])  # noqa: E731
    assert dist(traj_stop) < dist(traj_cv) - 5.0
    assert traj_stop.states[:, EgoIndex.X].max() + 4.049 < 77.75
    assert traj_cv.duration_s >= 8.0 - 1e-9


def test_emergency_brake_when_every_proposal_collides():
    # a car coming head-on in ego's lane, 15 m ahead: no proposal avoids it
    log, scene = scene_with(agent_x=69.0, agent_speed=10.0, ego_speed=4.0, agent_heading=np.pi)
    planner = PDMClosedPlanner(PDMClosedConfig(strict=True))
    traj = plan(planner, log, scene)
    step = planner.last_step
    assert (step.scores.no_collision == 0.0).all()
    assert step.emergency_brake and step.chosen == -1
    speeds = traj.states[:, EgoIndex.VX]
    assert speeds[-1] == pytest.approx(0.0) and (np.diff(speeds) <= 1e-9).all()
    assert planner.generate_planner_report()["num_emergency_brakes"] == 1


def test_no_brake_above_max_speed():
    log, scene = scene_with(agent_x=90.0, agent_speed=10.0, ego_speed=10.0, agent_heading=np.pi)
    planner = PDMClosedPlanner(PDMClosedConfig(strict=True))
    plan(planner, log, scene)
    assert not planner.last_step.emergency_brake  # tuplan_garage brakes only at <= 5 m/s


def test_bad_route_raises_at_initialize_when_strict_and_brakes_otherwise():
    road = straight_map()
    planner = PDMClosedPlanner(PDMClosedConfig(strict=True))
    with pytest.raises(MapError, match="empty route"):
        planner.initialize(PlannerInitialization(road, (), np.zeros(3), "x"))
    with pytest.raises(MapError, match="nope"):
        planner.initialize(PlannerInitialization(road, ("rb0", "nope"), np.zeros(3), "x"))
    log, scene = scene_with(agent_x=80.0, agent_speed=10.0)
    planner = PDMClosedPlanner()
    planner.initialize(PlannerInitialization(log.map, ("rb0", "nope"), log.mission_goal, "x"))
    traj = planner.compute_planner_trajectory(PlannerInput(0, scene))
    assert traj.states[-1, EgoIndex.VX] == pytest.approx(0.0)
    assert "no roadblock 'nope'" in planner.generate_planner_report()["initialize_failure"]
    with pytest.raises(RuntimeError, match="initialize"):
        PDMClosedPlanner().compute_planner_trajectory(None)


def test_ego_off_the_map_falls_back_to_braking():
    log, scene = scene_with(agent_x=80.0, agent_speed=10.0, ego_y=100.0)
    planner = PDMClosedPlanner()
    traj = plan(planner, log, scene)
    report = planner.generate_planner_report()
    assert report["num_fallbacks"] == 1 and "route lane" in report["fallbacks"][0]["reason"]
    assert traj.states[-1, EgoIndex.VX] == pytest.approx(0.0)
    traj.validate()
    with pytest.raises(MapError):
        plan(PDMClosedPlanner(PDMClosedConfig(strict=True)), log, scene)


def test_registry_and_timings():
    planner = build_planner("pdm_closed")
    assert isinstance(planner, PDMClosedPlanner) and planner.name() == "pdm_closed"
    log, scene = scene_with(agent_x=80.0, agent_speed=10.0)
    plan(planner, log, scene)
    report = planner.generate_planner_report()
    assert report["num_steps"] == 1 and report["num_fallbacks"] == 0
    assert all(np.isfinite(report[f"{k}_mean_ms"]) for k in ("forecast", "proposals", "simulation", "scoring"))


class TwoFuturesModel:
    """Mode 0 (p = 0.7): constant velocity; mode 1 (p = 0.3): the agent stops where it is."""

    def predict(self, scene, horizon_steps, dt):
        cv = ConstantVelocityMotionModel().predict(scene, horizon_steps, dt)
        stop = StopsNowModel().predict(scene, horizon_steps, dt)
        poses = np.stack([cv.poses[:, 0], stop.poses[:, 0]], axis=1)  # [N, 2, T+1, 3]
        vel = np.stack([cv.velocities[:, 0], stop.velocities[:, 0]], axis=1)
        probs = np.tile([0.7, 0.3], (cv.num_agents, 1))
        return AgentForecast(cv.ids, cv.types, cv.sizes, poses, cv.valid, dt, probabilities=probs, velocities=vel)


def test_multimodal_forecast_most_likely_or_all_modes():
    log, scene = scene_with(agent_x=80.0, agent_speed=12.0)
    base = plan(PDMClosedPlanner(PDMClosedConfig(strict=True)), log, scene).states
    likely = plan(PDMClosedPlanner(PDMClosedConfig(strict=True), TwoFuturesModel()), log, scene).states
    np.testing.assert_array_equal(likely, base)
    cautious = plan(PDMClosedPlanner(PDMClosedConfig(strict=True, observation_modes="all"), TwoFuturesModel()), log, scene).states
    stopped = plan(PDMClosedPlanner(PDMClosedConfig(strict=True), StopsNowModel()), log, scene).states
    np.testing.assert_allclose(cautious, stopped)


def test_log_replay_motion_model_and_forecast_errors():
    from betop_planner.planners.pdm import LogReplayMotionModel
    from betop_planner.planners.pdm.motion_models import ForecastError

    log, scene = scene_with(agent_x=80.0, agent_speed=12.0)
    fc = LogReplayMotionModel(log).predict(scene, 40, DT)
    cv = ConstantVelocityMotionModel().predict(scene, 40, DT)
    np.testing.assert_allclose(fc.poses, cv.poses, atol=1e-9)  # the logged agent does drive at constant velocity
    with pytest.raises(ForecastError, match="probabilities"):
        AgentForecast(cv.ids, cv.types, cv.sizes, np.repeat(cv.poses, 2, axis=1), cv.valid, DT)
    with pytest.raises(ForecastError, match="horizon_steps"):
        ConstantVelocityMotionModel().predict(scene, -1, DT)
