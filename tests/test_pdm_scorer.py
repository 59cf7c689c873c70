"""PDM scorer on hand-built proposals: multipliers, at-fault rule, progress normalisation, versions."""

from __future__ import annotations

import numpy as np
import pytest
from metrics_fixtures import ego_from_xy, straight_map

from betop_planner.common.state import AgentType, EgoIndex
from betop_planner.evaluation.pdm_score import scorer_config
from betop_planner.metrics.pdm_scorer import PDMScorer, PDMScorerConfig, aggregate_progress, batched_comfort, ego_areas
from betop_planner.planners.pdm.motion_models import AgentForecast
from betop_planner.planners.pdm.observation import PDMObservation
from betop_planner.scenarios import generate

DT = 0.1
T = 40
ROUTE = ("rb0", "rb1", "rb2")
CENTRELINE = np.array([[0.0, 0.0], [300.0, 0.0]])


def straight(x0: float, speed: float, y: float = 0.0, steps: int = T) -> np.ndarray:
    """[steps + 1, 9] eastbound constant-speed states."""
    t = DT * np.arange(steps + 1)
    states = ego_from_xy(np.stack([x0 + speed * t, np.full_like(t, y)], -1))
    states[:, EgoIndex.VX] = speed
    states[:, EgoIndex.AX] = 0.0
    return states


def observation(agents, ego_state: np.ndarray, steps: int = T + 10) -> PDMObservation:
    """agents: list of (x, y, heading, speed, type); constant-velocity boxes 4.5 x 2."""
    n = len(agents)
    t = DT * np.arange(steps + 1)
    poses = np.zeros((n, steps + 1, 3))
    vel = np.zeros((n, steps + 1, 2))
    for i, (x, y, h, v, _) in enumerate(agents):
        poses[i, :, 0] = x + v * np.cos(h) * t
        poses[i, :, 1] = y + v * np.sin(h) * t
        poses[i, :, 2] = h
        vel[i] = [v * np.cos(h), v * np.sin(h)]
    fc = AgentForecast(
        np.array([f"a{i}" for i in range(n)], dtype=object),
        [a[4] for a in agents],
        np.tile([4.5, 2.0], (n, 1)),
        poses,
        np.ones((n, steps + 1), bool),
        DT,
        velocities=vel,
    )
    return PDMObservation.from_forecast(fc, ego_state)


@pytest.fixture(scope="module")
def road():
    return straight_map()


def test_multipliers_collision_offroad_and_safe(road):
    safe = straight(50.0, 4.0)  # stops short of the car's rear (72.75) over 4 s: front at 70.05
    collide = straight(50.0, 10.0)  # runs into the stopped car
    offroad = straight(50.0, 4.0, y=9.0)  # north of the road (its edge is y = 6)
    states = np.stack([safe, collide, offroad])
    obs = observation([(75.0, 0.0, 0.0, 0.0, int(AgentType.VEHICLE))], safe[0])
    s = PDMScorer(road, ROUTE).score(states, obs, CENTRELINE, DT)
    assert s.no_collision.tolist() == [1.0, 0.0, 1.0]
    assert s.drivable_area.tolist() == [1.0, 1.0, 0.0]
    assert s.score[1] == 0.0 and s.score[2] == 0.0
    assert s.score[0] > 0.0
    # stopped track: at fault, and the collision time is when the bumper reaches 72.75
    assert s.collision_time_s[1] == pytest.approx((72.75 - 4.049 - 50.0) / 10.0, abs=0.11)
    assert s.best == 0


def test_static_object_collision_halves(road):
    ego = straight(50.0, 10.0)
    obs = observation([(75.0, 0.0, 0.0, 0.0, int(AgentType.STATIC))], ego[0])
    s = PDMScorer(road, ROUTE).score(ego[None], obs, CENTRELINE, DT)
    assert s.no_collision[0] == 0.5


def test_hit_from_behind_is_not_at_fault(road):
    ego = straight(50.0, 4.0)
    obs = observation([(38.0, 0.0, 0.0, 15.0, int(AgentType.VEHICLE))], ego[0])  # fast car closing from behind
    s = PDMScorer(road, ROUTE).score(ego[None], obs, CENTRELINE, DT)
    assert s.no_collision[0] == 1.0
    assert np.isinf(s.collision_time_s[0])


def test_ttc_violation_only_for_agents_ahead(road):
    t = DT * np.arange(T + 1)
    v = np.maximum(10.0 - 2.5 * t, 0.0)  # stops after 20 m, front bumper at 74.05
    x = 50.0 + np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * DT)])
    ego = ego_from_xy(np.stack([x, np.zeros_like(x)], -1))
    ego[:, EgoIndex.VX] = v
    ahead = observation([(76.8, 0.0, 0.0, 0.0, int(AgentType.VEHICLE))], ego[0])  # rear 0.5 m beyond the stop
    s = PDMScorer(road, ROUTE).score(ego[None], ahead, CENTRELINE, DT)
    assert s.no_collision[0] == 1.0 and s.ttc[0] == 0.0
    ego = straight(50.0, 10.0)
    beside = observation([(60.0, 4.0, 0.0, 10.0, int(AgentType.VEHICLE))], ego[0])  # in the next lane, same speed
    assert PDMScorer(road, ROUTE).score(ego[None], beside, CENTRELINE, DT).ttc[0] == 1.0
    free = observation([], ego[0])
    s = PDMScorer(road, ROUTE).score(ego[None], free, CENTRELINE, DT)
    assert s.ttc[0] == 1.0 and s.score[0] == pytest.approx(1.0)


def test_progress_normalised_by_best_proposal(road):
    states = np.stack([straight(50.0, 4.0), straight(50.0, 8.0)])
    s = PDMScorer(road, ROUTE).score(states, observation([], states[0, 0]), CENTRELINE, DT)
    assert s.progress_raw == pytest.approx([16.0, 32.0], abs=1e-6)
    assert s.progress == pytest.approx([0.5, 1.0], abs=1e-6)
    assert s.score[0] == pytest.approx((5 * 0.5 + 5 + 2) / 12)


def test_progress_threshold_and_zero_multiplier():
    assert aggregate_progress(np.array([0.05, 0.0]), np.array([1.0, 1.0]), 0.1).tolist() == [1.0, 1.0]
    assert aggregate_progress(np.array([0.05, 0.0]), np.array([1.0, 0.0]), 0.1).tolist() == [1.0, 0.0]
    assert aggregate_progress(np.array([2.0, 4.0]), np.array([1.0, 1.0]), 5.0).tolist() == [1.0, 1.0]
    assert aggregate_progress(np.array([2.0, 4.0]), np.array([1.0, 1.0]), 0.1).tolist() == [0.5, 1.0]
    # a colliding proposal's progress does not set the normalisation
    assert aggregate_progress(np.array([2.0, 10.0]), np.array([1.0, 0.0]), 0.1).tolist() == [1.0, 0.0]


def test_driving_direction_in_oncoming_lane(road):
    # ego drives east in the westbound lane (centre y = -4) at 5 m/s: 20 m in oncoming traffic
    wrong = straight(50.0, 5.0, y=-4.0)
    obs = observation([], wrong[0])
    tuplan = PDMScorer(road, ROUTE).score(wrong[None], obs, CENTRELINE, DT)
    assert tuplan.driving_direction[0] == 0.0  # contiguous stretch: 20 m >= 6 m
    v10 = PDMScorer(road, ROUTE, scorer_config("v1.0")).score(wrong[None], obs, CENTRELINE, DT)
    v11 = PDMScorer(road, ROUTE, scorer_config("v1.1")).score(wrong[None], obs, CENTRELINE, DT)
    assert v10.driving_direction[0] == 0.5 and v11.driving_direction[0] == 0.5  # 1 s window: 5 m
    assert v10.score[0] == pytest.approx(0.5 * v11.score[0])
    assert v11.score[0] == pytest.approx(1.0)


def test_versions_progress_threshold(road):
    # reference 3 m, planner 1.5 m of progress: normalised under v1.0, not under v1.1 (5 m threshold)
    states = np.stack([straight(50.0, 0.75), straight(50.0, 0.375)])
    obs = observation([], states[0, 0])
    v10 = PDMScorer(road, ROUTE, scorer_config("v1.0")).score(states, obs, CENTRELINE, DT)
    v11 = PDMScorer(road, ROUTE, scorer_config("v1.1")).score(states, obs, CENTRELINE, DT)
    assert v10.progress[1] == pytest.approx(0.5, abs=1e-6)
    assert v11.progress[1] == 1.0


def test_comfort_flags_harsh_braking():
    t = DT * np.arange(T + 1)
    v = np.maximum(10.0 - 8.0 * t, 0.0)  # 8 m/s^2 braking: beyond nuPlan's -4.05
    x = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * DT)])
    harsh = ego_from_xy(np.stack([x, np.zeros_like(x)], -1))
    assert batched_comfort(np.stack([straight(0.0, 10.0), harsh]), DT).tolist() == [True, False]


def test_bad_inputs(road):
    scorer = PDMScorer(road, ROUTE)
    obs = observation([], straight(0.0, 1.0)[0])
    with pytest.raises(ValueError, match="proposal states"):
        scorer.score(np.zeros((2, 41, 5)), obs, CENTRELINE, DT)
    with pytest.raises(ValueError, match="empty route"):
        PDMScorer(road, ())
    with pytest.raises(ValueError, match="non-negative"):
        PDMScorerConfig(progress_weight=-1.0)


def test_ego_areas_trust_a_lane_for_the_drivable_area_only_where_the_lane_lies_inside_it():
    # a roadblock whose outline covers only the first 60 m of its 100 m lane (as a map's own
    # outlines may): points in the rest of the lane are in the lane but off the drivable area
    from metrics_fixtures import LANE_WIDTH, _lane
    from shapely.geometry import box

    from betop_planner.maps.map_model import Roadblock, RoadMap

    half = LANE_WIDTH / 2
    road = RoadMap(
        "partial",
        [_lane("a", "rba", 0.0, 100.0, 0.0, 15.0), _lane("b", "rbb", 0.0, 100.0, LANE_WIDTH, 15.0)],
        [Roadblock("rba", ("a",), polygon=box(0.0, -half, 60.0, half)), Roadblock("rbb", ("b",))],
    )
    assert not road.lane_in_drivable_interior("a") and road.lane_in_drivable_interior("b")
    xs = np.array([10.0, 59.0, 61.0, 90.0])  # footprints centred in lane a, a 1 m square each
    centers = np.stack([xs, np.zeros_like(xs)], -1)[:, None]  # [B, 1, 2]
    corners = centers[..., None, :] + np.array([[0.5, 0.5], [-0.5, 0.5], [-0.5, -0.5], [0.5, -0.5]])  # [B, 1, 4, 2]
    got = ego_areas(road, ["a", "b"], np.array([True, True]), corners, centers, centers)[1]
    np.testing.assert_array_equal(got[:, 0], [False, False, True, True])
    np.testing.assert_array_equal(got, ~road.is_in_drivable_area(corners).all(-1))


def test_ego_areas_box_prefilter_gives_the_polygon_test_s_answer():
    # the bounding-box prefilter must answer exactly as testing every point against every lane,
    # also for points on and beyond the boxes' edges and in curved connectors
    import shapely

    log = generate("unprotected_left_turn", 10000)
    ego = log.ego[log.num_history]
    lanes = log.map.lanes_in_radius(ego[:2], 60.0)
    lane_ids = [ln.id for ln in lanes]
    on_route = np.array([i % 2 == 0 for i in range(len(lane_ids))])
    rng = np.random.default_rng(0)
    centers = ego[:2] + rng.uniform(-70.0, 70.0, size=(30, 41, 2))  # [B, T, 2]
    bounds = np.array([ln.polygon.bounds for ln in lanes])  # points exactly on box edges
    centers[0, : len(lanes)] = bounds[:41, :2]
    corners = centers[..., None, :] + rng.normal(0.0, 2.0, size=(30, 41, 4, 2))
    rear = centers + rng.normal(0.0, 1.5, size=(30, 41, 2))
    got = ego_areas(log.map, lane_ids, on_route, corners, centers, rear)

    pts = np.concatenate([corners, centers[..., None, :], rear[..., None, :]], axis=-2)
    inside = np.stack([shapely.contains_xy(ln.polygon, pts[..., 0], pts[..., 1]) for ln in lanes])  # [L, B, T, 6]
    assert inside.any() and (~inside).any()
    corners_in, center_in = inside[..., :4], inside[..., 4]
    connector = np.array([ln.is_connector for ln in lanes])
    assert connector.any()
    want = (
        (corners_in.any(-1).sum(0) > 1) & ~corners_in.all(-1).any(0),
        ~log.map.is_in_drivable_area(corners).all(-1),
        ~center_in[on_route].any(0),
        inside[connector, ..., 5].any(0),
    )
    for g, w in zip(got, want):
        np.testing.assert_array_equal(g, w)
    assert all(w.any() for w in want)


def test_boxes_hit_answers_as_testing_every_pair_also_at_the_bounding_circles_edge():
    # the squared-distance prefilter must keep every pair the exact test finds touching: boxes
    # meeting corner to corner lie exactly the sum of their half diagonals apart
    from betop_planner.metrics.pdm_scorer import boxes_hit
    from betop_planner.metrics.samples import boxes_intersect

    rng = np.random.default_rng(3)
    ego = np.concatenate([rng.uniform(-8.0, 8.0, (20, 6, 1, 2)), rng.uniform(-np.pi, np.pi, (20, 6, 1, 1))], -1)  # [B, T, 1, 3]
    objects = np.concatenate([rng.uniform(-8.0, 8.0, (1, 6, 5, 2)), rng.uniform(-np.pi, np.pi, (1, 6, 5, 1))], -1)  # [1, T, M, 3]
    length, width = rng.uniform(1.0, 5.0, 5), rng.uniform(0.5, 2.5, 5)
    # object 0 (the ego box's shape, scaled) at step 0 touches candidate 0's box corner to corner,
    # the two diagonals on one line: the centres lie exactly the circles' reach apart
    length[0], width[0] = 6.0, 3.0
    ego[0, 0, 0] = (0.0, 0.0, 0.0)
    objects[0, 0, 0] = (2.0 + 0.5 * length[0], 1.0 + 0.5 * width[0], 0.0)
    mask = rng.uniform(size=(1, 6, 5)) < 0.8
    mask[0, 0, 0] = True
    got = boxes_hit(ego, 4.0, 2.0, objects, length, width, mask)
    shape = got.shape
    every = (np.broadcast_to(ego, shape + (3,)), 4.0, 2.0, np.broadcast_to(objects, shape + (3,)))
    want = boxes_intersect(*every, np.broadcast_to(length, shape), np.broadcast_to(width, shape)) & np.broadcast_to(mask, shape)
    np.testing.assert_array_equal(got, want)
    assert got[0, 0, 0] and got.any() and (~got).any()
    # one millimetre farther apart along the diagonal the corners no longer meet
    objects[0, 0, 0, :2] += 1e-3
    assert not boxes_hit(ego, 4.0, 2.0, objects, length, width, mask)[0, 0, 0]
