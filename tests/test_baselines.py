"""Baseline planners: constant velocity, log replay and the IDM planner on hand-built roads."""

from __future__ import annotations

from typing import Dict, Optional, Sequence

import numpy as np
import pytest

from betop_planner.common.geometry import project_points
from betop_planner.common.state import AgentIndex, AgentType, EgoIndex, TrafficLightStatus
from betop_planner.common.vehicle import PACIFICA
from betop_planner.maps.map_model import Lane, MapError, Roadblock, RoadMap, StopLine
from betop_planner.planners.baselines import (
    ConstantVelocityPlanner,
    LogReplayConfig,
    LogReplayPlanner,
    PlannerConfigError,
    braking_speeds,
)
from betop_planner.planners.idm_planner import IDMPlanner, IDMPlannerConfig
from betop_planner.planners.interface import PlannerInitialization, PlannerInput
from betop_planner.planners.registry import available_planners, build_planner
from betop_planner.scene import AgentTracks, ScenarioLog, Scene, TrafficLights

LANE_WIDTH = 3.5
ROUTE = ("rb0", "rbc", "rb1")
CONNECTOR_START_X = 100.0  # stop point of the light-controlled connector "c0"


def _lane(lane_id: str, rb: str, x0: float, x1: float, y: float, **kw) -> Lane:
    c = np.stack([np.linspace(x0, x1, 21), np.full(21, y)], -1)
    return Lane(lane_id, rb, c, c + [0.0, LANE_WIDTH / 2], c - [0.0, LANE_WIDTH / 2], **kw)


def straight_road_map(speed_limit: float = 10.0, with_stop_line: bool = False, road_end: float = 300.0) -> RoadMap:
    """Two lanes along +x (l0 at y=0, l1 at y=3.5), a light-controlled connector block at x 100..120, then more road."""
    lanes = [
        _lane("l0", "rb0", 0, 100, 0.0, speed_limit=speed_limit, successors=("c0",), left_neighbor="l1"),
        _lane("l1", "rb0", 0, 100, LANE_WIDTH, speed_limit=speed_limit, successors=("c1",), right_neighbor="l0"),
        _lane(
            "c0", "rbc", 100, 120, 0.0, speed_limit=speed_limit, predecessors=("l0",), successors=("m0",), is_connector=True, has_traffic_light=True
        ),
        _lane(
            "c1",
            "rbc",
            100,
            120,
            LANE_WIDTH,
            speed_limit=speed_limit,
            predecessors=("l1",),
            successors=("m1",),
            is_connector=True,
            has_traffic_light=True,
        ),
        _lane("m0", "rb1", 120, road_end, 0.0, speed_limit=speed_limit, predecessors=("c0",), left_neighbor="m1"),
        _lane("m1", "rb1", 120, road_end, LANE_WIDTH, speed_limit=speed_limit, predecessors=("c1",), right_neighbor="m0"),
    ]
    rbs = [
        Roadblock("rb0", ("l1", "l0"), successors=("rbc",)),
        Roadblock("rbc", ("c1", "c0"), is_connector=True, predecessors=("rb0",), successors=("rb1",)),
        Roadblock("rb1", ("m1", "m0"), predecessors=("rbc",)),
    ]
    stops = [StopLine("s0", np.array([[96, -1.7], [97, -1.7], [97, 1.7], [96, 1.7]]), "c0")] if with_stop_line else []
    return RoadMap("straight", lanes, rbs, stop_lines=stops)


def ego_history(x: float, y: float, heading: float, speed: float, num: int = 21, dt: float = 0.1) -> np.ndarray:
    """[num, 9] history at constant speed ending at (x, y, heading)."""
    t = dt * np.arange(-(num - 1), 1)
    hist = np.zeros((num, EgoIndex.SIZE))
    hist[:, EgoIndex.X] = x + speed * t * np.cos(heading)
    hist[:, EgoIndex.Y] = y + speed * t * np.sin(heading)
    hist[:, EgoIndex.HEADING] = heading
    hist[:, EgoIndex.VX] = speed
    return hist


def agent_tracks(agents: Sequence[Dict[str, float]], num: int = 21, dt: float = 0.1) -> AgentTracks:
    """Agents moving at constant world velocity, present (last step) at the given pose."""
    if not agents:
        return AgentTracks.empty(num)
    t = dt * np.arange(-(num - 1), 1)
    states = np.zeros((len(agents), num, AgentIndex.SIZE))
    for i, a in enumerate(agents):
        vx, vy = a.get("vx", 0.0), a.get("vy", 0.0)
        states[i, :, AgentIndex.X] = a["x"] + vx * t
        states[i, :, AgentIndex.Y] = a["y"] + vy * t
        states[i, :, AgentIndex.HEADING] = a.get("heading", 0.0)
        states[i, :, AgentIndex.VX] = vx
        states[i, :, AgentIndex.VY] = vy
    return AgentTracks(
        np.array([a.get("id", f"a{i}") for i, a in enumerate(agents)], dtype=object),
        np.array([a.get("type", int(AgentType.VEHICLE)) for a in agents]),
        np.array([[a.get("length", 4.5), a.get("width", 2.0)] for a in agents]),
        states,
        np.ones((len(agents), num), dtype=bool),
    )


def make_scene(
    road_map: RoadMap,
    ego: np.ndarray,
    agents: Optional[AgentTracks] = None,
    lights: Optional[Dict[str, TrafficLightStatus]] = None,
    iteration: int = 0,
    route: Sequence[str] = ROUTE,
) -> Scene:
    """A scene on the given map."""
    return Scene(
        "test/0",
        iteration,
        0.1 * iteration,
        road_map,
        tuple(route),
        np.array([290.0, 0.0, 0.0]),
        ego,
        agents if agents is not None else AgentTracks.empty(len(ego)),
        dict(lights or {}),
    )


def _init(planner, road_map: RoadMap, route: Sequence[str] = ROUTE) -> None:
    planner.initialize(PlannerInitialization(road_map, tuple(route), np.array([290.0, 0.0, 0.0]), "test/0"))


def closed_loop(planner, road_map: RoadMap, ego0: np.ndarray, steps: int, agents_fn=None, lights_fn=None):
    """Run a planner with perfect tracking (next ego = plan state at +0.1 s). :return: [steps+1, 9] ego states, plans."""
    hist = ego0.copy()
    egos, plans = [hist[-1].copy()], []
    for i in range(steps):
        agents = agents_fn(i) if agents_fn else None
        lights = lights_fn(i) if lights_fn else None
        scene = make_scene(road_map, hist, agents, lights, iteration=i)
        plan = planner.compute_planner_trajectory(PlannerInput(i, scene))
        plan.validate()
        nxt = plan.states[1].copy()
        hist = np.concatenate([hist[1:], nxt[None]], 0)
        egos.append(nxt)
        plans.append(plan)
    return np.asarray(egos), plans


def _strict_idm(**kw) -> IDMPlanner:
    return IDMPlanner(IDMPlannerConfig(strict=True, **kw))


# ---------------------------------------------------------------------------------------------- constant velocity


def test_constant_velocity_is_a_straight_line_at_present_speed():
    m = straight_road_map()
    heading, speed = 0.7, 6.0
    ego = ego_history(10.0, 2.0, heading, speed)
    planner = ConstantVelocityPlanner()
    _init(planner, m)
    plan = planner.compute_planner_trajectory(PlannerInput(3, make_scene(m, ego, iteration=3)))
    plan.validate()
    assert len(plan.states) == 81 and plan.start_time_s == pytest.approx(0.3)
    np.testing.assert_array_equal(plan.states[0], ego[-1])
    t = 0.1 * np.arange(81)
    np.testing.assert_allclose(plan.states[:, EgoIndex.X], 10.0 + speed * t * np.cos(heading), atol=1e-9)
    np.testing.assert_allclose(plan.states[:, EgoIndex.Y], 2.0 + speed * t * np.sin(heading), atol=1e-9)
    np.testing.assert_allclose(plan.states[:, EgoIndex.HEADING], heading)
    np.testing.assert_allclose(plan.states[1:, EgoIndex.VX], speed, atol=1e-9)
    np.testing.assert_allclose(plan.states[1:, EgoIndex.STEERING], 0.0, atol=1e-9)
    assert planner.generate_planner_report()["num_steps"] == 1


def test_braking_speeds_reach_zero_and_reject_bad_decel():
    v = braking_speeds(6.0, 3.0, 80)
    assert v[0] == 6.0 and v[-1] == 0.0 and np.all(np.diff(v) <= 0) and v[20] == 0.0 and v[19] > 0
    with pytest.raises(PlannerConfigError, match="deceleration"):
        braking_speeds(1.0, 0.0)


# ---------------------------------------------------------------------------------------------- log replay


def _log(road_map: RoadMap, total_steps: int) -> ScenarioLog:
    t = 0.1 * np.arange(total_steps)
    ego = np.zeros((total_steps, EgoIndex.SIZE))
    ego[:, EgoIndex.X] = 5.0 + 4.0 * t + 0.1 * t**2  # accelerating, so steps are distinguishable
    ego[:, EgoIndex.VX] = 4.0 + 0.2 * t
    lights = TrafficLights(("c0",), np.zeros((total_steps, 1)))
    return ScenarioLog("test/0", "test", road_map, ROUTE, np.array([290.0, 0, 0]), ego, AgentTracks.empty(total_steps), lights)


def test_log_replay_returns_the_log_future():
    m = straight_road_map()
    log = _log(m, 250)
    planner = LogReplayPlanner()
    assert planner.requires_scenario
    planner.initialize_with_log(log)
    _init(planner, m)
    for it in (0, 57, 149):
        scene = log.scene_at(it)
        plan = planner.compute_planner_trajectory(PlannerInput(it, scene))
        plan.validate()
        np.testing.assert_array_equal(plan.states[0], log.ego[log.step_index(it)])
        np.testing.assert_array_equal(plan.states[1:], log.future_ego(it))
        assert plan.start_time_s == pytest.approx(scene.time_s)
    report = planner.generate_planner_report()
    assert report["num_steps"] == 3 and report["num_padded_steps"] == 0


def test_log_replay_pads_a_short_log_and_needs_the_log():
    m = straight_road_map()
    log = _log(m, 170)  # no future after the last iteration
    planner = LogReplayPlanner(LogReplayConfig(num_future_steps=80))
    with pytest.raises(RuntimeError, match="initialize_with_log"):
        _init(planner, m)
    planner.initialize_with_log(log)
    _init(planner, m)
    plan = planner.compute_planner_trajectory(PlannerInput(149, log.scene_at(149)))
    plan.validate()
    assert planner.generate_planner_report()["num_padded_steps"] == 80
    last = log.ego[-1]
    np.testing.assert_allclose(np.diff(plan.states[:, EgoIndex.X]), 0.1 * last[EgoIndex.VX], rtol=1e-9)
    with pytest.raises(ValueError, match="other/1"):
        planner.initialize(PlannerInitialization(m, ROUTE, np.zeros(3), "other/1"))


# ---------------------------------------------------------------------------------------------- IDM planner


def test_idm_accelerates_toward_the_speed_limit_on_an_empty_road():
    m = straight_road_map(speed_limit=15.0, road_end=3000.0)  # far end: the route end must not slow ego
    planner = _strict_idm()
    _init(planner, m)
    plan = planner.compute_planner_trajectory(PlannerInput(0, make_scene(m, ego_history(10.0, 0.0, 0.0, 2.0))))
    plan.validate()
    np.testing.assert_array_equal(plan.states[0], ego_history(10.0, 0.0, 0.0, 2.0)[-1])
    v = plan.states[1:-1, EgoIndex.VX]
    assert np.all(np.diff(v) > -1e-6) and v[-1] > 8.0 and v.max() <= 15.0
    np.testing.assert_allclose(plan.states[:, EgoIndex.Y], 0.0, atol=1e-6)  # on the centreline
    # closed loop: speed settles at the limit (15 m/s, not the config fallback of 10)
    egos, _ = closed_loop(_init_and_return(_strict_idm(), m), m, ego_history(10.0, 0.0, 0.0, 12.0), 100)
    assert abs(egos[-1, EgoIndex.VX] - 15.0) < 0.5 and egos[:, EgoIndex.VX].max() < 15.3


def _init_and_return(planner, road_map):
    _init(planner, road_map)
    return planner


def test_idm_falls_back_to_target_velocity_without_speed_limit():
    m = straight_road_map(speed_limit=15.0)
    planner = _init_and_return(_strict_idm(use_speed_limit=False, target_velocity=5.0), m)
    egos, _ = closed_loop(planner, m, ego_history(10.0, 0.0, 0.0, 5.0), 30)
    np.testing.assert_allclose(egos[:, EgoIndex.VX], 5.0, atol=0.1)


@pytest.mark.parametrize("update_interval", [0.1, 0.5])
def test_idm_stops_behind_a_stopped_car_without_passing_it(update_interval):
    m = straight_road_map()
    car = agent_tracks([{"x": 60.0, "y": 0.2, "length": 4.5}])
    rear_of_car = 60.0 - 2.25
    planner = _init_and_return(_strict_idm(idm_update_interval=update_interval), m)
    egos, plans = closed_loop(planner, m, ego_history(10.0, 0.0, 0.0, 10.0), 150, agents_fn=lambda i: car)
    fronts = egos[:, EgoIndex.X] + PACIFICA.front_length
    assert fronts.max() < rear_of_car  # never touches it
    assert rear_of_car - fronts[-1] < 3.0  # and does stop close behind it, not far away
    assert egos[-1, EgoIndex.VX] < 0.05
    # once the car is within the occupancy radius (40 m from ego's box centre) no plan drives through it
    seen = [p for p in plans if 60.0 - (p.states[0, EgoIndex.X] + PACIFICA.rear_axle_to_center) < 40.0]
    assert len(seen) > 100
    assert max(p.states[:, EgoIndex.X].max() for p in seen) + PACIFICA.front_length <= rear_of_car + 1e-6
    assert planner.generate_planner_report()["lead_counts"]["agent"] > 0


def test_idm_keeps_a_gap_to_a_slower_moving_car():
    m = straight_road_map()
    lead_speed = 4.0

    def agents(i):
        return agent_tracks([{"x": 45.0 + lead_speed * 0.1 * i, "y": 0.0, "vx": lead_speed}])

    planner = _init_and_return(_strict_idm(), m)
    egos, _ = closed_loop(planner, m, ego_history(10.0, 0.0, 0.0, 9.0), 120, agents_fn=agents)
    lead_rear = 45.0 + lead_speed * 0.1 * np.arange(len(egos)) - 2.25
    gaps = lead_rear - (egos[:, EgoIndex.X] + PACIFICA.front_length)
    assert gaps.min() > 1.0  # at least min_gap_to_lead_agent
    assert abs(egos[-1, EgoIndex.VX] - lead_speed) < 1.0  # and follows rather than stops


def test_idm_ignores_agents_in_the_adjacent_lane_and_behind():
    m = straight_road_map()
    ego = ego_history(20.0, 0.0, 0.0, 8.0)
    others = agent_tracks(
        [
            {"x": 30.0, "y": LANE_WIDTH, "id": "left"},  # stopped in the neighbour lane
            {"x": 12.0, "y": 0.0, "id": "behind"},  # stopped behind ego
        ]
    )
    p_empty = _init_and_return(_strict_idm(), m).compute_planner_trajectory(PlannerInput(0, make_scene(m, ego)))
    p_others = _init_and_return(_strict_idm(), m).compute_planner_trajectory(PlannerInput(0, make_scene(m, ego, others)))
    np.testing.assert_allclose(p_others.states, p_empty.states)
    # the same car moved into ego's lane ahead does change the plan
    ahead = agent_tracks([{"x": 30.0, "y": 0.5}])
    p_ahead = _init_and_return(_strict_idm(), m).compute_planner_trajectory(PlannerInput(0, make_scene(m, ego, ahead)))
    assert p_ahead.states[-1, EgoIndex.X] < p_empty.states[-1, EgoIndex.X] - 10.0


@pytest.mark.parametrize("with_stop_line", [False, True])
def test_idm_stops_at_a_red_light_and_goes_on_green(with_stop_line):
    m = straight_road_map(with_stop_line=with_stop_line)
    stop_x = 96.0 if with_stop_line else CONNECTOR_START_X
    red_until = 120

    def lights(i):
        status = TrafficLightStatus.RED if i < red_until else TrafficLightStatus.GREEN
        return {"c0": status, "c1": TrafficLightStatus.GREEN}

    planner = _init_and_return(_strict_idm(), m)
    egos, _ = closed_loop(planner, m, ego_history(50.0, 0.0, 0.0, 10.0), 200, lights_fn=lights)
    fronts = egos[:, EgoIndex.X] + PACIFICA.front_length
    assert fronts[: red_until + 1].max() < stop_x  # held before the stop point while red
    assert stop_x - fronts[red_until] < 3.0 and egos[red_until, EgoIndex.VX] < 0.05
    assert fronts[-1] > CONNECTOR_START_X + 5.0  # and crosses after green
    assert planner.generate_planner_report()["lead_counts"]["red_light"] > 0


def test_idm_lateral_offset_converges_to_the_centreline():
    m = straight_road_map()
    ego = ego_history(20.0, 0.8, 0.0, 8.0)
    plan = _init_and_return(_strict_idm(), m).compute_planner_trajectory(PlannerInput(0, make_scene(m, ego)))
    plan.validate()
    y = plan.states[:, EgoIndex.Y]
    assert y[0] == pytest.approx(0.8) and abs(y[-1]) < 1e-6 and np.all(np.diff(y) <= 1e-9)
    assert np.all(np.abs(np.diff(y)) < 0.2)  # no jump to the centreline


def test_idm_initialize_validates_the_route():
    m = straight_road_map()
    # strict: the route's problem is raised (debugging); otherwise every step brakes with it (tests/test_planner_guard.py)
    with pytest.raises(MapError, match="nowhere"):
        _init(_strict_idm(), m, route=("rb0", "nowhere"))
    with pytest.raises(MapError, match="empty route"):
        _init(_strict_idm(), m, route=())
    planner = IDMPlanner()
    _init(planner, m, route=())
    plan = planner.compute_planner_trajectory(PlannerInput(0, make_scene(m, ego_history(10, 0, 0, 5))))
    assert plan.states[-1, EgoIndex.VX] == pytest.approx(0.0)
    assert "empty route" in planner.generate_planner_report()["initialize_failure"]
    with pytest.raises(RuntimeError, match="initialize"):
        IDMPlanner().compute_planner_trajectory(PlannerInput(0, make_scene(m, ego_history(10, 0, 0, 5))))


def test_idm_without_a_route_lane_near_ego_brakes_and_reports_why():
    m = straight_road_map()
    ego = ego_history(50.0, 40.0, 0.0, 6.0)  # 40 m beside the road
    planner = _init_and_return(IDMPlanner(), m)
    plan = planner.compute_planner_trajectory(PlannerInput(7, make_scene(m, ego, iteration=7)))
    plan.validate()
    v = plan.states[1:, EgoIndex.VX]
    assert np.all(np.diff(plan.states[:, EgoIndex.X]) >= 0) and v[-1] < 1e-6
    np.testing.assert_allclose(plan.states[:, EgoIndex.Y], 40.0)
    report = planner.generate_planner_report()
    assert report["num_fallbacks"] == 1 and report["fallbacks"][0]["iteration"] == 7
    assert "no route lane" in report["fallbacks"][0]["reason"]
    with pytest.raises(MapError, match="no route lane"):
        _init_and_return(_strict_idm(), m).compute_planner_trajectory(PlannerInput(0, make_scene(m, ego)))


def test_idm_reanchors_after_a_lane_change():
    m = straight_road_map()
    planner = _init_and_return(_strict_idm(), m)
    planner.compute_planner_trajectory(PlannerInput(0, make_scene(m, ego_history(20.0, 0.0, 0.0, 8.0))))
    assert planner.path.lane_ids[0] == "l0"
    plan = planner.compute_planner_trajectory(PlannerInput(1, make_scene(m, ego_history(22.0, LANE_WIDTH, 0.0, 8.0), iteration=1)))
    assert planner.path.lane_ids[0] == "l1" and planner.generate_planner_report()["num_path_builds"] == 2
    np.testing.assert_allclose(plan.states[:, EgoIndex.Y], LANE_WIDTH, atol=1e-6)


def test_idm_config_errors_name_the_field():
    with pytest.raises(PlannerConfigError, match="decel_max"):
        IDMPlannerConfig(decel_max=-1.0)
    with pytest.raises(PlannerConfigError, match="planned_trajectory_samples"):
        IDMPlannerConfig(planned_trajectory_samples=0)


def test_idm_report_has_timing():
    m = straight_road_map()
    planner = _init_and_return(_strict_idm(), m)
    car = agent_tracks([{"x": 60.0, "y": 0.0}, {"x": 40.0, "y": LANE_WIDTH, "vx": 5.0}])
    closed_loop(planner, m, ego_history(10.0, 0.0, 0.0, 8.0), 20, agents_fn=lambda i: car)
    report = planner.generate_planner_report()
    assert report["num_steps"] == 20
    assert 0 < report["mean_compute_ms"] <= report["p95_compute_ms"] <= report["max_compute_ms"]


# ---------------------------------------------------------------------------------------------- registry


def test_registry_builds_each_baseline_with_keyword_config():
    assert {"log_replay", "constant_velocity", "idm"} <= set(available_planners())
    idm = build_planner("idm", target_velocity=7.0, decel_max=2.5)
    assert isinstance(idm, IDMPlanner) and idm.config.target_velocity == 7.0 and idm.config.decel_max == 2.5
    assert isinstance(build_planner("constant_velocity"), ConstantVelocityPlanner)
    assert build_planner("log_replay").requires_scenario
    with pytest.raises(ValueError, match="available"):
        build_planner("nope")
    with pytest.raises(PlannerConfigError, match="tarket_velocity"):
        build_planner("idm", tarket_velocity=3.0)


def _lane_from_centerline(lane_id: str, rb: str, c: np.ndarray, **kw) -> Lane:
    d = np.gradient(c, axis=0)
    n = np.stack([-d[:, 1], d[:, 0]], -1) / np.linalg.norm(d, axis=-1, keepdims=True) * LANE_WIDTH / 2
    return Lane(lane_id, rb, c, c + n, c - n, **kw)


def test_idm_follows_a_curved_route_and_stops_for_a_car_after_the_turn():
    # east along y=0 to (50, 0), a left quarter circle of radius 20 to (70, 20), then north
    phi = np.linspace(0.0, np.pi / 2, 31)
    turn = np.array([50.0, 20.0]) + 20.0 * np.stack([np.sin(phi), -np.cos(phi)], -1)
    lanes = [
        _lane_from_centerline("a", "rba", np.stack([np.linspace(0, 50, 11), np.zeros(11)], -1), speed_limit=8.0, successors=("t",)),
        _lane_from_centerline("t", "rbt", turn, speed_limit=8.0, predecessors=("a",), successors=("b",), is_connector=True),
        _lane_from_centerline("b", "rbb", np.stack([np.full(11, 70.0), np.linspace(20, 120, 11)], -1), speed_limit=8.0, predecessors=("t",)),
    ]
    rbs = [
        Roadblock("rba", ("a",), successors=("rbt",)),
        Roadblock("rbt", ("t",), is_connector=True, predecessors=("rba",), successors=("rbb",)),
        Roadblock("rbb", ("b",), predecessors=("rbt",)),
    ]
    m = RoadMap("curve", lanes, rbs)
    route = ("rba", "rbt", "rbb")
    planner = _strict_idm()
    _init(planner, m, route)
    ego = ego_history(45.0, 0.0, 0.0, 8.0)  # box centre within the 40 m occupancy radius of the car below
    plan = planner.compute_planner_trajectory(PlannerInput(0, make_scene(m, ego, route=route)))
    plan.validate()
    line = m.lane_path_centerline(("a", "t", "b"))
    _, lateral, _ = project_points(line, plan.states[:, :2])
    assert np.abs(lateral).max() < 0.05  # on the curved centreline
    assert plan.states[-1, EgoIndex.Y] > 30.0 and abs(plan.states[-1, EgoIndex.HEADING] - np.pi / 2) < 0.05
    # a stopped car just after the turn, facing north, is ahead on the path: ego stops behind it
    car = agent_tracks([{"x": 70.0, "y": 30.0, "heading": np.pi / 2}])
    planner2 = _strict_idm()
    _init(planner2, m, route)
    plan_car = planner2.compute_planner_trajectory(PlannerInput(0, make_scene(m, ego, car, route=route)))
    front = plan_car.states[-1, :2] + PACIFICA.front_length * np.array(
        [np.cos(plan_car.states[-1, EgoIndex.HEADING]), np.sin(plan_car.states[-1, EgoIndex.HEADING])]
    )
    assert 30.0 - 2.25 - 3.0 < front[1] < 30.0 - 2.25 and plan_car.states[-1, EgoIndex.VX] < 1.0  # closing in at a crawl
