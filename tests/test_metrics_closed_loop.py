"""Closed-loop metrics on hand-built cases with answers worked out from nuPlan's rules."""

from __future__ import annotations

import math

import numpy as np
import pytest
from metrics_fixtures import (
    DT,
    NUM_HISTORY_STEPS,
    NUM_ITERATIONS,
    constant_speed_ego,
    ego_from_xy,
    make_history,
    make_log,
    moving_track,
    straight_map,
    tracks,
)

from betop_planner.common.state import AgentType, EgoIndex
from betop_planner.common.vehicle import PACIFICA
from betop_planner.metrics import MetricInputError, closed_loop_metrics, weighted_score
from betop_planner.metrics.collisions import CollisionType, find_collisions
from betop_planner.metrics.route import map_queries
from betop_planner.metrics.samples import agent_samples, boxes_intersect, ego_samples
from betop_planner.metrics.ttc import time_to_collision

H, I = NUM_HISTORY_STEPS, NUM_ITERATIONS
S = I - 1  # nuPlan's metrics see one sample per planner call
EGO_X0, EGO_V = 10.0, 10.0


@pytest.fixture(scope="module")
def road():
    return straight_map(speed_limit=15.0)


@pytest.fixture(scope="module")
def log(road):
    return make_log(road, constant_speed_ego(EGO_X0, EGO_V, t0=H))


def _expert_run(log):
    return log.ego[H : H + I].copy()


def _collisions(history):
    q = map_queries(history.log.map)
    ego = ego_samples(history.ego[:S], DT)
    agents = agent_samples(history.agents, S)
    return find_collisions(ego, agents, q.in_common_or_connected(q.corners_route(ego.corners)))


# ------------------------------------------------------------------------------------ collisions
def test_expert_replay_scores_like_nuplan(log):
    m = closed_loop_metrics(make_history(log, _expert_run(log)))
    for name in (
        "no_ego_at_fault_collisions",
        "drivable_area_compliance",
        "driving_direction_compliance",
        "ego_is_making_progress",
        "time_to_collision_within_bound",
        "speed_limit_compliance",
        "ego_is_comfortable",
    ):
        assert m[name] == 1.0, name
    # ego is scored over the 149 planner calls, the expert over all 150 states: 148 / 149 steps
    assert m["ego_progress_along_expert_route"] == pytest.approx((S - 1) / (I - 1), abs=1e-9)
    assert m["score"] == pytest.approx((5 * (S - 1) / (I - 1) + 5 + 4 + 2) / 16, abs=1e-9)


def test_rear_end_into_stopped_car_is_at_fault(log):
    car_x = 60.0
    history = make_history(log, _expert_run(log), tracks([moving_track(car_x, 0.0, 0.0)], [AgentType.VEHICLE]))
    result = _collisions(history)
    assert len(result.collisions) == 1
    c = result.collisions[0]
    # ego's front bumper reaches the car's rear bumper at x = car_x - 2.25
    t_hit = (car_x - 2.25 - PACIFICA.front_length - EGO_X0) / EGO_V
    assert c.sample == math.ceil(round(t_hit / DT, 9))
    assert c.collision_type == CollisionType.STOPPED_TRACK_COLLISION and c.at_fault
    assert c.delta_v == pytest.approx(0.5 * EGO_V)
    m = closed_loop_metrics(history)
    assert m["no_ego_at_fault_collisions"] == 0.0
    assert m["time_to_collision_within_bound"] == 0.0
    assert m["score"] == 0.0


def test_hit_from_behind_while_stopped_is_not_at_fault(log):
    ego = constant_speed_ego(50.0, 0.0, num_steps=I)
    history = make_history(log, ego, tracks([moving_track(20.0, 0.0, 5.0)], [AgentType.VEHICLE]))
    result = _collisions(history)
    assert [c.collision_type for c in result.collisions] == [CollisionType.STOPPED_EGO_COLLISION]
    assert not result.collisions[0].at_fault
    assert closed_loop_metrics(history)["no_ego_at_fault_collisions"] == 1.0


def test_active_rear_collision_is_not_at_fault(log):
    # ego creeps at 2 m/s, a car behind closes at 8 m/s
    ego = constant_speed_ego(50.0, 2.0, num_steps=I)
    history = make_history(log, ego, tracks([moving_track(30.0, 0.0, 8.0)], [AgentType.VEHICLE]))
    result = _collisions(history)
    assert [c.collision_type for c in result.collisions] == [CollisionType.ACTIVE_REAR_COLLISION]
    assert closed_loop_metrics(history)["no_ego_at_fault_collisions"] == 1.0


def test_moving_car_ahead_hit_by_front_bumper_is_at_fault(log):
    history = make_history(log, _expert_run(log), tracks([moving_track(40.0, 0.0, 4.0)], [AgentType.VEHICLE]))
    result = _collisions(history)
    assert [c.collision_type for c in result.collisions] == [CollisionType.ACTIVE_FRONT_COLLISION]
    assert closed_loop_metrics(history)["no_ego_at_fault_collisions"] == 0.0


def _lateral_swipe(log, ego_y: float):
    # a car overtakes on the left lane and cuts into ego's side at 45 deg while ego is at y = ego_y
    ego = constant_speed_ego(10.0, 5.0, y=ego_y, num_steps=I)
    t0 = 60
    ego_center_x = 10.0 + 5.0 * t0 * DT + PACIFICA.rear_axle_to_center
    car = moving_track(ego_center_x, ego_y + 3.6, 8.0, heading=-np.pi / 4, t0=t0)
    return make_history(log, ego, tracks([car], [AgentType.VEHICLE]))


def test_lateral_collision_fault_depends_on_lane_occupancy(log):
    in_lane = _collisions(_lateral_swipe(log, 0.0))
    assert [c.collision_type for c in in_lane.collisions] == [CollisionType.ACTIVE_LATERAL_COLLISION]
    assert not in_lane.collisions[0].at_fault and in_lane.score == 1.0
    # straddling lanes a and b (a lane change): the same swipe counts against ego
    straddling = _collisions(_lateral_swipe(log, 2.0))
    assert [c.collision_type for c in straddling.collisions] == [CollisionType.ACTIVE_LATERAL_COLLISION]
    assert straddling.collisions[0].at_fault and straddling.score == 0.0


@pytest.mark.parametrize(
    "types, expected",
    [
        ([AgentType.PEDESTRIAN], 0.0),
        ([AgentType.BICYCLE], 0.0),
        ([AgentType.STATIC], 0.5),
        ([AgentType.STATIC, AgentType.STATIC], 0.0),
    ],
)
def test_collision_weighting_by_object_type(log, types, expected):
    objs = [moving_track(40.0 + 30.0 * i, 0.0, 0.0) for i in range(len(types))]
    history = make_history(log, _expert_run(log), tracks(objs, types, [[0.8, 0.8]] * len(types)))
    assert len(_collisions(history).collisions) == len(types)
    assert closed_loop_metrics(history)["no_ego_at_fault_collisions"] == expected


def test_a_track_collides_only_once(log):
    # ego and a stopped car overlap over many samples: one collision
    ego = constant_speed_ego(50.0, 0.3, num_steps=I)
    car = moving_track(50.0 + 5.5, 0.0, 0.0)
    result = _collisions(make_history(log, ego, tracks([car], [AgentType.VEHICLE])))
    assert len(result.collisions) == 1


# ------------------------------------------------------------------------------ drivable area
def _drift(log, y_final: float):
    # ego slides north (heading kept at 0, so corners sit at y +- half width) from y = 0 to
    # y_final between samples 50 and 100, then stays there
    k = np.arange(I)
    y = np.clip((k - 50) / 50.0, 0.0, 1.0) * y_final
    x = EGO_X0 + EGO_V * k * DT
    return make_history(log, ego_from_xy(np.stack([x, y], -1)))


def test_leaving_the_road_fails_drivable_area(log):
    # lane b's left edge is y = 6: with half width 1.1485 the corner ends 0.5 m beyond it
    assert closed_loop_metrics(_drift(log, 6.0 + 0.5 - PACIFICA.half_width))["drivable_area_compliance"] == 0.0


def test_corner_within_tolerance_passes_drivable_area(log):
    # 0.2 m beyond the edge: off the lanes but within 0.3 m of the lane ego's centre is in
    assert closed_loop_metrics(_drift(log, 6.0 + 0.2 - PACIFICA.half_width))["drivable_area_compliance"] == 1.0


# -------------------------------------------------------------------------- driving direction
@pytest.mark.parametrize("speed, expected", [(1.5, 1.0), (3.0, 0.5), (10.0, 0.0)])
def test_wrong_way_driving_direction(log, speed, expected):
    # eastwards in the westbound lane o0: the worst 11-sample window covers 1.1 s of travel
    assert 1.1 * speed < 2.0 or expected < 1.0
    ego = constant_speed_ego(20.0, speed, y=-4.0, num_steps=I)
    assert closed_loop_metrics(make_history(log, ego))["driving_direction_compliance"] == expected


# ----------------------------------------------------------------------------------- progress
def test_standing_still_kills_progress(log):
    ego = constant_speed_ego(EGO_X0, 0.0, num_steps=I)
    m = closed_loop_metrics(make_history(log, ego))
    expert_progress = EGO_V * (I - 1) * DT
    assert m["ego_progress_along_expert_route"] == pytest.approx(2.0 / expert_progress)
    assert m["ego_is_making_progress"] == 0.0
    assert m["score"] == 0.0


def test_half_speed_progress_ratio(log):
    ego = constant_speed_ego(EGO_X0, EGO_V / 2, num_steps=I)
    m = closed_loop_metrics(make_history(log, ego))
    expected = (EGO_V / 2 * (S - 1) * DT) / (EGO_V * (I - 1) * DT)
    assert m["ego_progress_along_expert_route"] == pytest.approx(expected, abs=1e-9)
    assert m["ego_is_making_progress"] == 1.0


def test_progress_counts_skipped_roadblocks(road):
    # poses 5 s apart: the expert passes rb0, rb1, rb2; an ego pose may jump from rb0 into rb2
    from betop_planner.metrics.progress import progress_ratio

    q = map_queries(road)
    expert = np.array([[50.0, 0.0], [150.0, 0.0], [250.0, 0.0]])
    ratio, ego_p, expert_p = progress_ratio(q, np.array([[50.0, 0.0], [150.0, 0.0]]), expert)
    assert expert_p == pytest.approx(200.0) and ego_p == pytest.approx(100.0) and ratio == pytest.approx(0.5)
    # rb1 is skipped between the two ego poses: its baseline still counts
    ratio, ego_p, _ = progress_ratio(q, np.array([[50.0, 0.0], [250.0, 0.0]]), expert)
    assert ego_p == pytest.approx(200.0) and ratio == pytest.approx(1.0)


# -------------------------------------------------------------------------------- speed limit
def test_over_speed_segment(road):
    log = make_log(straight_map(speed_limit=10.0), constant_speed_ego(EGO_X0, 9.0, t0=H))
    speed = np.full(I, 9.0)
    speed[20:70] = 11.5  # 1.5 m/s over the limit for 50 samples
    x = EGO_X0 + np.concatenate([[0.0], np.cumsum(speed[:-1] * DT)])
    ego = ego_from_xy(np.stack([x, np.zeros(I)], -1))
    ego[:, EgoIndex.VX] = speed
    m = closed_loop_metrics(make_history(log, ego))
    duration = (S - 1) * DT
    expected = 1.0 - 50 * 1.5 * DT / (2.23 * duration)
    assert m["speed_limit_compliance"] == pytest.approx(expected, abs=1e-9)


def test_unknown_speed_limit_is_no_violation():
    log = make_log(straight_map(speed_limit=None), constant_speed_ego(EGO_X0, 30.0, t0=H))
    assert closed_loop_metrics(make_history(log, log.ego[H : H + I]))["speed_limit_compliance"] == 1.0


# ------------------------------------------------------------------------------------ comfort
def test_jerky_speed_profile_is_uncomfortable(log):
    k = np.arange(I)
    accel = np.where((k // 5) % 2 == 0, 2.0, -2.0)  # +-2 m/s^2 switching every 0.5 s
    speed = 10.0 + np.concatenate([[0.0], np.cumsum(accel[:-1] * DT)])
    x = EGO_X0 + np.concatenate([[0.0], np.cumsum(speed[:-1] * DT)])
    ego = ego_from_xy(np.stack([x, np.zeros(I)], -1))
    m = closed_loop_metrics(make_history(log, ego))
    assert m["ego_is_comfortable"] == 0.0


def test_smooth_acceleration_is_comfortable(log):
    t = np.arange(I) * DT
    x = EGO_X0 + 5.0 * t + 0.5 * 1.0 * t**2  # 1 m/s^2 from 5 m/s
    ego = ego_from_xy(np.stack([x, np.zeros(I)], -1))
    assert closed_loop_metrics(make_history(log, ego))["ego_is_comfortable"] == 1.0


def test_hard_braking_is_uncomfortable(log):
    t = np.arange(I) * DT
    v = np.maximum(10.0 - 5.0 * t, 0.0)  # -5 m/s^2 is beyond nuPlan's -4.05
    x = EGO_X0 + np.concatenate([[0.0], np.cumsum(v[:-1] * DT)])
    ego = ego_from_xy(np.stack([x, np.zeros(I)], -1))
    assert closed_loop_metrics(make_history(log, ego))["ego_is_comfortable"] == 0.0


# ---------------------------------------------------------------------------------------- TTC
def test_closing_on_a_leader_violates_ttc(log):
    # leader at 5 m/s; ego at 10 m/s until the bumper gap is 3 m, then matches the leader's speed
    gap, lead_v = 3.0, 5.0
    switch = 40
    speed = np.where(np.arange(I) < switch, 10.0, lead_v)
    x = EGO_X0 + np.concatenate([[0.0], np.cumsum(speed[:-1] * DT)])
    ego = ego_from_xy(np.stack([x, np.zeros(I)], -1))
    ego[:, EgoIndex.VX] = speed
    lead_center = x[switch] + PACIFICA.front_length + gap + 2.25
    leader = moving_track(lead_center, 0.0, lead_v, t0=switch)
    history = make_history(log, ego, tracks([leader], [AgentType.VEHICLE]))
    assert not _collisions(history).collisions
    q = map_queries(log.map)
    es, ags = ego_samples(ego[:S], DT), agent_samples(history.agents, S)
    ttc = time_to_collision(
        es,
        ags,
        q.in_common_or_connected(q.corners_route(es.corners)),
        q.in_intersection(es.rear_axle[:, :2]),
        np.full(1, 10**9),
        np.zeros(0, dtype=np.int64),
    )
    # at 10 m/s the last sample before the switch sees the 5 m/s leader (0.5 s of closing) ~0.7 s away
    assert 0.2 < ttc.min() < 0.95
    # after matching speeds nothing closes any more
    assert np.isinf(ttc[switch + 1 :]).all()
    assert closed_loop_metrics(history)["time_to_collision_within_bound"] == 0.0


def test_stopped_behind_a_stopped_leader_keeps_ttc(log):
    ego = constant_speed_ego(50.0, 0.0, num_steps=I)
    leader = moving_track(50.0 + PACIFICA.front_length + 0.5 + 2.25, 0.0, 0.0)
    history = make_history(log, ego, tracks([leader], [AgentType.VEHICLE]))
    assert closed_loop_metrics(history)["time_to_collision_within_bound"] == 1.0


def test_following_at_equal_speed_keeps_ttc(log):
    lead_center = EGO_X0 + PACIFICA.front_length + 4.0 + 2.25
    history = make_history(log, _expert_run(log), tracks([moving_track(lead_center, 0.0, EGO_V)], [AgentType.VEHICLE]))
    assert closed_loop_metrics(history)["time_to_collision_within_bound"] == 1.0


# -------------------------------------------------------------------------------- aggregation
def test_cls_formula_multipliers_times_weighted_mean():
    metrics = {
        "no_ego_at_fault_collisions": 1.0,
        "drivable_area_compliance": 1.0,
        "ego_is_making_progress": 1.0,
        "driving_direction_compliance": 0.5,
        "ego_progress_along_expert_route": 0.8,
        "time_to_collision_within_bound": 1.0,
        "speed_limit_compliance": 0.5,
        "ego_is_comfortable": 0.0,
    }
    assert weighted_score(metrics) == pytest.approx(0.5 * (5 * 0.8 + 5 * 1.0 + 4 * 0.5 + 2 * 0.0) / 16)
    assert weighted_score({**metrics, "no_ego_at_fault_collisions": 0.0}) == 0.0
    assert weighted_score({**metrics, "score": 123.0}) == weighted_score(metrics)


def test_closed_loop_score_matches_formula_on_a_run(log):
    m = closed_loop_metrics(_drift(log, 6.0 + 0.2 - PACIFICA.half_width))
    mult = m["no_ego_at_fault_collisions"] * m["drivable_area_compliance"] * m["ego_is_making_progress"] * m["driving_direction_compliance"]
    avg = (
        5 * m["ego_progress_along_expert_route"]
        + 5 * m["time_to_collision_within_bound"]
        + 4 * m["speed_limit_compliance"]
        + 2 * m["ego_is_comfortable"]
    ) / 16
    assert m["score"] == pytest.approx(mult * avg)
    assert all(0.0 <= v <= 1.0 for v in m.values())


# ----------------------------------------------------------------------------- inputs / geometry
def test_too_short_history_raises(log):
    history = make_history(log, _expert_run(log)[:1], trajectories=[])
    with pytest.raises(MetricInputError, match="metric samples"):
        closed_loop_metrics(history)


def test_box_intersection_matches_shapely():
    import shapely

    from betop_planner.common.geometry import box_corners

    rng = np.random.default_rng(0)
    a = np.concatenate([rng.uniform(-3, 3, (500, 2)), rng.uniform(-np.pi, np.pi, (500, 1))], -1)
    b = np.concatenate([rng.uniform(-3, 3, (500, 2)), rng.uniform(-np.pi, np.pi, (500, 1))], -1)
    la, wa, lb, wb = rng.uniform(0.5, 5, (4, 500))
    ours = boxes_intersect(a, la, wa, b, lb, wb)
    ref = shapely.intersects(shapely.polygons(box_corners(a, la, wa)), shapely.polygons(box_corners(b, lb, wb)))
    assert ours.tolist() == ref.tolist()
    assert 0 < ours.sum() < len(ours)


# ------------------------------------------------------------------------------------ junction
def test_overlapping_connectors_are_culled_to_the_one_taken():
    from metrics_fixtures import junction_map

    q = map_queries(junction_map())
    pts = np.stack([np.linspace(95.0, 112.0, 18), np.zeros(18)], -1)
    raw = q.containing(pts)
    assert any(len(c) == 2 for c in raw)  # both connectors hold the first metres past the fork
    route = [[q.lane_ids[i] for i in r] for r in q.driven_route(pts)]
    assert all(r in (["in"], ["c_s"], []) for r in route) and ["c_s"] in route


def test_connector_speed_limit_is_the_largest_of_its_neighbours():
    from metrics_fixtures import TOTAL_STEPS, junction_map, left_turn_xy, route_log

    # limits: in 10, out_l 8, the connector none -> nuPlan takes max(in, out_l) = 10 on it
    road = junction_map(limit_in=10.0, limit_left=8.0)
    speed = 9.0
    pose = left_turn_xy(speed, TOTAL_STEPS, x0=40.0 - speed * H * DT)
    expert = ego_from_xy(pose[:, :2], pose[:, 2])
    log = route_log(road, expert, ("rb_in", "rbc_l", "rb_out_l"))
    ego = expert[H : H + I].copy()
    ego[:, EgoIndex.VX], ego[:, EgoIndex.VY] = speed, 0.0
    m = closed_loop_metrics(make_history(log, ego))
    centre = ego_samples(ego[:S], DT).center
    on_out_l = int((centre[:, 1] > 15.0).sum())  # centre past the connector's end line: lane out_l
    assert 0 < on_out_l < S
    expected = 1.0 - on_out_l * (speed - 8.0) * DT / (2.23 * (S - 1) * DT)
    assert m["speed_limit_compliance"] == pytest.approx(expected, abs=1e-9)
    assert m["drivable_area_compliance"] == 1.0 and m["driving_direction_compliance"] == 1.0


def test_unobserved_track_steps_are_ignored(log):
    from betop_planner.scene import AgentTracks

    # a stopped car on ego's path that is only observed after ego has passed it; NaN while unobserved
    car = moving_track(60.0, 0.0, 0.0)
    car[:100] = np.nan
    valid = np.zeros((1, I), dtype=bool)
    valid[0, 100:] = True
    agents = AgentTracks(np.array(["car"], dtype=object), np.array([AgentType.VEHICLE]), np.array([[4.5, 2.0]]), car[None], valid)
    with np.errstate(all="raise"):
        m = closed_loop_metrics(make_history(log, _expert_run(log), agents))
    assert m["no_ego_at_fault_collisions"] == 1.0 and m["time_to_collision_within_bound"] == 1.0
