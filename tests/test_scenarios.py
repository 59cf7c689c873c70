"""The synthetic interactive world: driver rules on hand-built cases, every scenario type's
expert log (validity, safety, interaction), determinism, suites and bad input."""

from __future__ import annotations

import json
from typing import Dict, Tuple

import numpy as np
import pytest
import shapely

from betop_planner.common.geometry import box_corners
from betop_planner.common.state import NUM_FUTURE_STEPS, NUM_HISTORY_STEPS, NUM_ITERATIONS, AgentIndex, AgentType, EgoIndex, TrafficLightStatus
from betop_planner.common.vehicle import PACIFICA, rear_axle_to_center
from betop_planner.scenarios import maps as M
from betop_planner.scenarios.actors import ActorSpec, Maneuver, Personality, SimulationResult
from betop_planner.scenarios.catalog import EGO_ID, SCENARIO_TYPES
from betop_planner.scenarios.driver import simulate_actors
from betop_planner.scenarios.driver_params import IMPATIENCE_FLOOR
from betop_planner.scenarios.generator import ScenarioGenerationError, generate, generate_with_result
from betop_planner.scenarios.paths import build_path
from betop_planner.scenarios.suites import SUITES, SuiteError, parse_scenarios, suite
from betop_planner.scene import ScenarioLog

T = NUM_HISTORY_STEPS + NUM_ITERATIONS + NUM_FUTURE_STEPS
SEED = SUITES["mini"].first_seed  # any seed must pass; this one is the CI suite's first


# ------------------------------------------------------------------------------------- helpers
def _car(actor_id: str, path, station: float, speed: float, u: float = 0.5, **kw) -> ActorSpec:
    return ActorSpec(actor_id, AgentType.VEHICLE, 4.8, 1.9, path, station, speed, Personality.from_assertiveness(u), **kw)


def _boxes(log: ScenarioLog) -> Tuple[np.ndarray, np.ndarray]:
    """[A, T, 4, 2] footprints (ego first) and [A, T] validity."""
    ego = box_corners(rear_axle_to_center(log.ego[:, :3]), PACIFICA.length, PACIFICA.width)
    ag = log.agents
    others = box_corners(ag.states[..., :3], ag.sizes[:, None, 0], ag.sizes[:, None, 1])
    valid = np.concatenate([np.ones((1, log.num_steps), bool), ag.valid])
    return np.concatenate([ego[None], others]), valid


def _collisions(log: ScenarioLog) -> list:
    boxes, valid = _boxes(log)
    polys = shapely.polygons(boxes)  # [A, T]
    names = [EGO_ID] + list(log.agents.ids)
    hits = []
    for i in range(len(names)):
        for j in range(i + 1, len(names)):
            both = valid[i] & valid[j]
            hit = shapely.intersects(polys[i, both], polys[j, both])
            if hit.any():
                hits.append((names[i], names[j], int(np.flatnonzero(both)[np.argmax(hit)])))
    return hits


def _collisions_xy(res: SimulationResult, length: float = 4.8, width: float = 1.9) -> int:
    """Steps at which two equally sized simulated cars overlap."""
    polys = shapely.polygons(box_corners(res.poses, length, width))  # [N, T]
    hits = 0
    for i in range(len(res.ids)):
        for j in range(i + 1, len(res.ids)):
            both = res.valid[i] & res.valid[j]
            hits += int(shapely.intersects(polys[i, both], polys[j, both]).sum())
    return hits


# ------------------------------------------------------------------------------------- driver rules
def test_car_following_keeps_a_gap_and_matches_the_leader() -> None:
    road = M.straight_road(M.StraightRoadConfig(num_backward=0))
    path = build_path(road, tuple(M.road_lane_id("fwd", k, 0) for k in range(4)))
    slow = _car("lead", path, 60.0, 5.0, speed_schedule=((0, 5.0 / M.URBAN_SPEED_LIMIT),))
    res = simulate_actors([_car("follower", path, 10.0, 12.0), slow], 200)
    gap = res.stations[1] - res.stations[0] - 4.8
    assert gap.min() > 1.0
    assert abs(res.speeds[0, -1] - res.speeds[1, -1]) < 0.3
    assert res.speeds[0, :20].max() > 11.0  # it really was faster before closing in


def test_red_light_stops_before_the_stop_line_and_green_releases() -> None:
    road = M.intersection(M.IntersectionConfig(traffic_lights=True))
    lanes = ("in_1_0", M.connector_lane_id(1, "straight", 0), "out_3_0")
    path = build_path(road, lanes)
    status = np.full(200, int(TrafficLightStatus.RED))
    status[120:] = int(TrafficLightStatus.GREEN)
    res = simulate_actors([_car("car", path, path.lane_starts[1] - 50.0, 10.0)], 200, {lanes[1]: status})
    front = res.stations[0] + 2.4
    stop = path.lane_starts[1]
    assert front[:120].max() <= stop + 1e-6
    assert res.speeds[0, 100:120].max() < 0.2
    assert front[-1] > stop + 20.0


def test_left_turn_yields_to_oncoming_straight_and_goes_without_it() -> None:
    road = M.intersection(M.IntersectionConfig())
    left = build_path(road, ("in_1_0", M.connector_lane_id(1, "left", 0), "out_0_0"))
    straight = build_path(road, ("in_3_0", M.connector_lane_id(3, "straight", 0), "out_1_0"))
    d = left.lane_starts[1]
    turner = _car("turner", left, d - 30.0, 9.0, u=0.2)
    oncoming = _car("oncoming", straight, d - 32.0, 9.0)
    res = simulate_actors([turner, oncoming], 150)
    entry = res.zone_entry_steps(0, 1, [4.8, 4.8])
    assert entry is not None and entry[1] < entry[0], "the oncoming car has priority and goes first"
    assert res.yielded[0, 1] > 0 and res.yielded[1, 0] == 0
    alone = simulate_actors([turner], 150)
    assert alone.speeds[0].min() > res.speeds[0].min() + 2.0


def test_vehicle_yields_to_pedestrian_on_crosswalk() -> None:
    road = M.straight_road(M.StraightRoadConfig(crosswalk_x=120.0))
    path = build_path(road, tuple(M.road_lane_id("fwd", k, 0) for k in range(4)))
    walk = build_path(None, polyline=np.array([[120.0, -6.0], [120.0, 6.0]]), speed_limit=1.4, key="walk", extension=2.0)
    ped = ActorSpec("ped", AgentType.PEDESTRIAN, 0.6, 0.6, walk, 0.0, 0.0, Personality.from_assertiveness(0.8))
    car = _car("car", path, 60.0, 10.0)
    res = simulate_actors([car, ped], 200)
    entry = res.zone_entry_steps(0, 1, [4.8, 0.6])
    assert entry[1] < entry[0], "the pedestrian reaches the car's lane first"
    assert res.yielded[0, 1] > 0
    assert res.speeds[0].min() < simulate_actors([car], 200).speeds[0].min() - 2.0


def test_lane_change_completes_in_free_traffic_and_waits_for_a_gap() -> None:
    road = M.straight_road(M.StraightRoadConfig(num_forward=2, num_backward=0))
    path = build_path(road, tuple(M.road_lane_id("fwd", k, 0) for k in range(4)))
    changer = _car("changer", path, 50.0, 10.0, start_offset=-3.5, maneuver=Maneuver("lane_change", 0.0, earliest_step=10))
    res = simulate_actors([changer], 150)
    assert res.maneuver_step[0] == 10
    assert abs(res.offsets[0, -1]) < 1e-9 and res.offsets[0, 0] == -3.5
    # a faster, impolite car right beside it: the change waits until that car has pulled ahead
    blocker = _car("blocker", path, 52.0, 12.0, u=1.0)
    res = simulate_actors([changer, blocker], 250)
    t0 = res.maneuver_step[0]
    assert t0 > 10
    # it accepted a gap no shorter than its (impatience-shrunk) time gap at its speed
    style = changer.personality
    needed = 0.5 * style.min_gap + res.speeds[0, t0] * style.lane_change_gap * IMPATIENCE_FLOOR
    assert res.stations[1, t0] - res.stations[0, t0] - 4.8 >= needed
    assert _collisions_xy(res) == 0


def test_driver_bad_inputs() -> None:
    with pytest.raises(ValueError, match="assertiveness"):
        Personality.from_assertiveness(1.5)
    with pytest.raises(ValueError, match="kind"):
        Maneuver("u_turn", 0.0)
    with pytest.raises(ValueError, match="obstacle_id"):
        Maneuver("pass", 3.5)
    with pytest.raises(ValueError, match="at least one actor"):
        simulate_actors([], 10)


# ------------------------------------------------------------------------------------- generated logs
@pytest.fixture(scope="module")
def logs() -> Dict[str, Tuple[ScenarioLog, SimulationResult, ScenarioLog]]:
    out = {}
    for t in SCENARIO_TYPES:
        log, res = generate_with_result(t, SEED)
        out[t] = (log, res, generate(t, SEED, remove_key_agents=True))
    return out


def test_at_least_ten_types() -> None:
    assert len(SCENARIO_TYPES) >= 10


@pytest.mark.parametrize("scenario_type", SCENARIO_TYPES)
def test_shapes_and_validity(logs, scenario_type: str) -> None:
    log = logs[scenario_type][0]
    assert log.ego.shape == (T, int(EgoIndex.SIZE))
    assert log.agents.states.shape == (log.agents.num_agents, T, int(AgentIndex.SIZE))
    assert log.agents.valid.dtype == bool and log.agents.valid.any(1).all()
    assert log.traffic_lights.status.shape == (T, len(log.traffic_lights.lane_ids))
    assert np.all(log.agents.states[~log.agents.valid] == 0.0)
    np.testing.assert_allclose(log.mission_goal, log.ego[-1, :3])
    assert log.metadata["seed"] == SEED and log.metadata["outcome"]
    json.dumps(log.metadata)  # caches and result files store it as JSON
    for lid in log.traffic_lights.lane_ids:
        assert log.map.lane(lid).has_traffic_light
    # world-frame agent velocity agrees with the motion of the box
    ag = log.agents
    both = ag.valid[:, 1:] & ag.valid[:, :-1]
    fd = np.diff(ag.states[..., :2], axis=1) / 0.1
    err = np.linalg.norm(fd - ag.states[:, :-1, 3:5], axis=-1)[both]
    assert err.max() < 1.0


@pytest.mark.parametrize("scenario_type", SCENARIO_TYPES)
def test_no_collisions_between_actors(logs, scenario_type: str) -> None:
    assert _collisions(logs[scenario_type][0]) == []


@pytest.mark.parametrize("scenario_type", SCENARIO_TYPES)
def test_ego_in_drivable_area_on_route_within_limits(logs, scenario_type: str) -> None:
    log = logs[scenario_type][0]
    boxes, _ = _boxes(log)
    assert log.map.is_in_drivable_area(boxes[0]).all()
    centre = rear_axle_to_center(log.ego[:, :3])[:, :2]
    allowed = list(log.route_roadblock_ids) + list(log.metadata["passing_roadblock_ids"])
    area = shapely.union_all([log.map.roadblock(r).polygon for r in allowed]).buffer(0.1)
    assert shapely.contains_xy(area, centre[:, 0], centre[:, 1]).all()
    # the route is connected in driving order
    for a, b in zip(log.route_roadblock_ids[:-1], log.route_roadblock_ids[1:]):
        assert b in log.map.roadblock(a).successors
    speed = np.hypot(log.ego[:, EgoIndex.VX], log.ego[:, EgoIndex.VY])
    limit = log.map.speed_limit_at(centre)
    assert np.all(speed <= 1.1 * np.nan_to_num(limit, nan=np.inf))
    assert np.all(log.ego[:, EgoIndex.VX] > -0.05), "the expert never reverses"


def _interaction(log: ScenarioLog, res: SimulationResult, alone: ScenarioLog) -> Tuple[float, bool]:
    """(max change of ego's speed when the key agents are removed, whether a key agent gave way
    to ego: the driver recorded it yielding / opening a gap for ego for >= 0.5 s and its tracks
    show it slowing down)."""
    speed_change = float(np.abs(log.ego[:, EgoIndex.VX] - alone.ego[:, EgoIndex.VX]).max())
    e = res.index(EGO_ID)
    gave_way = False
    for kid in log.metadata["key_agent_ids"]:
        k = res.index(kid)
        if res.yielded[k, e] + res.cooperated[k, e] < 5:
            continue
        row = list(log.agents.ids).index(kid)
        v = np.linalg.norm(log.agents.states[row, :, 3:5], axis=-1)[log.agents.valid[row]]
        gave_way |= bool(v.max() - v.min() > 0.5)
    return speed_change, gave_way


@pytest.mark.parametrize("scenario_type", SCENARIO_TYPES)
def test_agent_speeds_within_limits(logs, scenario_type: str) -> None:
    ag = logs[scenario_type][0].agents
    road = logs[scenario_type][0].map
    speed = np.linalg.norm(ag.states[..., 3:5], axis=-1)[ag.valid]  # [V]
    limit = road.speed_limit_at(ag.states[..., :2][ag.valid])
    on_lane = np.isfinite(limit)
    assert on_lane.any()
    assert np.all(speed[on_lane] <= 1.1 * limit[on_lane])


@pytest.mark.parametrize("scenario_type", SCENARIO_TYPES)
def test_expert_log_is_interactive(logs, scenario_type: str) -> None:
    """Ego's motion changes when the key agents are removed, or a key agent gave way to ego."""
    log, res, alone = logs[scenario_type]
    speed_change, gave_way = _interaction(log, res, alone)
    assert speed_change > 0.5 or gave_way, (speed_change, log.metadata["outcome"])


def test_removing_key_agents_keeps_everything_else(logs) -> None:
    log, _, alone = logs["cut_in"]
    assert "cutter" in log.agents.ids and "cutter" not in alone.agents.ids
    assert set(alone.agents.ids) == set(log.agents.ids) - set(log.metadata["key_agent_ids"])
    np.testing.assert_array_equal(log.ego[0], alone.ego[0])


def test_determinism_bit_identical() -> None:
    a, b = generate("zipper_merge", 3), generate("zipper_merge", 3)
    np.testing.assert_array_equal(a.ego, b.ego)
    np.testing.assert_array_equal(a.agents.states, b.agents.states)
    np.testing.assert_array_equal(a.agents.valid, b.agents.valid)
    np.testing.assert_array_equal(a.traffic_lights.status, b.traffic_lights.status)
    assert a.metadata == b.metadata and list(a.agents.ids) == list(b.agents.ids)
    c = generate("zipper_merge", 4)
    assert c.ego.shape == a.ego.shape and not np.array_equal(c.ego, a.ego)


def test_bad_inputs_name_the_choices() -> None:
    with pytest.raises(ScenarioGenerationError, match="cut_in"):
        generate("flying_car", 0)
    with pytest.raises(ScenarioGenerationError, match="non-negative"):
        generate("cut_in", -1)
    with pytest.raises(ScenarioGenerationError, match="integer"):
        generate("cut_in", 1.5)


# ------------------------------------------------------------------------------------- suites
def test_suites_sizes_and_disjointness() -> None:
    train, val, test = (set(suite(n)) for n in ("train", "val", "test"))
    assert len(train) == 200 * len(SCENARIO_TYPES) and len(test) == 20 * len(SCENARIO_TYPES)
    assert not (test & train) and not (test & val) and not (train & val)
    assert set(suite("mini")) <= test and len(suite("mini")) == 2 * len(SCENARIO_TYPES)
    assert suite("val", ["cut_in"]) == [("cut_in", s) for s in range(200, 220)]
    large, pool, val_pool = set(suite("train_large")), set(suite("inter_pool")), set(suite("val_inter_pool"))
    assert len(large) == 1000 * len(SCENARIO_TYPES)
    assert not (large & (train | val | test | pool))
    # the Inter criterion's validation pool may be tuned on: it meets no other suite
    assert len(val_pool) == 240 * len(SCENARIO_TYPES)
    assert not (val_pool & (train | large | val | test | pool))
    assert set(suite("val_inter")) <= val_pool and set(suite("inter")) <= pool


def test_parse_scenarios() -> None:
    refs = parse_scenarios("cut_in:0-9,stop_and_go:3")
    assert refs == [("cut_in", s) for s in range(10)] + [("stop_and_go", 3)]
    assert parse_scenarios("all:5+7") == [(t, s) for t in SCENARIO_TYPES for s in (5, 7)]
    assert parse_scenarios("cut_in:1,cut_in:1-2") == [("cut_in", 1), ("cut_in", 2)]
    assert parse_scenarios("mini") == suite("mini")
    with pytest.raises(SuiteError, match="valid choices"):
        parse_scenarios("flying_car:1")
    with pytest.raises(SuiteError, match="bad seeds"):
        parse_scenarios("cut_in:9-3")
    with pytest.raises(SuiteError, match="valid choices"):
        suite("holdout")
    with pytest.raises(SuiteError, match="empty"):
        parse_scenarios(" ")


# ------------------------------------------------------------------------------------- wider sweep
@pytest.mark.slow
def test_sweep_safe_interactive_and_outcomes_vary() -> None:
    seeds = range(4)
    varied = 0
    for t in SCENARIO_TYPES:
        outcomes, interactive = set(), 0
        for s in seeds:
            log, res = generate_with_result(t, s)
            assert _collisions(log) == [], (t, s)
            boxes, _ = _boxes(log)
            assert log.map.is_in_drivable_area(boxes[0]).all(), (t, s)
            speed_change, gave_way = _interaction(log, res, generate(t, s, remove_key_agents=True))
            interactive += speed_change > 0.5 or gave_way
            outcomes.add(log.metadata["outcome"])
        assert interactive >= len(seeds) - 1, (t, interactive)
        varied += len(outcomes) > 1
    # who yields depends on the seed for (nearly) every type
    assert varied >= len(SCENARIO_TYPES) - 2
