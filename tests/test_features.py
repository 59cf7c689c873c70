"""Feature builder and collation on small hand-built scenes."""

from __future__ import annotations

import importlib.util
from typing import Dict, Optional, Sequence, Tuple

import numpy as np
import pytest
import torch

from betop_planner.common.state import AgentIndex, AgentType, EgoIndex, TrafficLightStatus
from betop_planner.common.vehicle import PACIFICA
from betop_planner.features.builder import (
    FeatureError,
    MapSegmentCache,
    build_features,
    build_sample,
    build_targets,
    crosswalk_axis,
)
from betop_planner.features.collate import CollateError, collate_samples
from betop_planner.features.spec import (
    AGENT_FEATURES,
    MAP_POINT_FEATURES,
    TARGET_FEATURES,
    AgentCategory,
    FeatureSpec,
    PolylineType,
)
from betop_planner.maps.map_model import Crosswalk, Lane, Roadblock, RoadMap
from betop_planner.scene import AgentTracks, ScenarioLog, TrafficLights

HISTORY = 20  # steps before the present
FUTURE = 80
DT = 0.1
T = HISTORY + 1 + FUTURE
TIMES = (np.arange(T) - HISTORY) * DT  # [T] present at 0


# ---------------------------------------------------------------------------------------------
# scene construction
# ---------------------------------------------------------------------------------------------


def _rigid(theta: float, shift: Tuple[float, float]):
    c, s = np.cos(theta), np.sin(theta)
    rot = np.array([[c, -s], [s, c]])

    def points(p: np.ndarray) -> np.ndarray:
        return np.asarray(p, dtype=np.float64) @ rot.T + np.asarray(shift)

    return points, rot


def _lane(lane_id: str, rb: str, centre: np.ndarray, tf, **kw) -> Lane:
    centre = np.asarray(centre, dtype=np.float64)
    d = np.diff(centre, axis=0)
    n = np.stack([-d[:, 1], d[:, 0]], -1) / np.linalg.norm(d, axis=-1, keepdims=True)
    n = np.concatenate([n, n[-1:]])
    return Lane(lane_id, rb, tf(centre), tf(centre + 1.75 * n), tf(centre - 1.75 * n), **kw)


def make_map(tf, lane_order: Sequence[int] = (0, 1, 2, 3), with_crosswalk: bool = True) -> RoadMap:
    xs = np.linspace(-150.0, 150.0, 61)
    lanes = [
        _lane("L0", "RB0", np.stack([xs, np.zeros_like(xs)], -1), tf, speed_limit=15.0, successors=("C0",)),
        _lane("L1", "RB0", np.stack([xs, np.full_like(xs, 3.5)], -1), tf),
        _lane(
            "C0", "RC0", np.array([[150.0, 0.0], [160.0, 5.0], [170.0, 10.0]]), tf, is_connector=True, has_traffic_light=True, predecessors=("L0",)
        ),
        _lane("L2", "RB1", np.array([[-150.0, -40.0], [150.0, -40.0]]), tf),
    ]
    lanes = [lanes[i] for i in lane_order]
    roadblocks = [
        Roadblock("RB0", ("L0", "L1"), successors=("RC0",)),
        Roadblock("RC0", ("C0",), is_connector=True, predecessors=("RB0",)),
        Roadblock("RB1", ("L2",)),
    ]
    crosswalks = [Crosswalk("X0", tf(np.array([[28.0, -2.0], [32.0, -2.0], [32.0, 6.0], [28.0, 6.0]])))] if with_crosswalk else []
    return RoadMap("test", lanes, roadblocks, crosswalks)


def _track(x0, y0, vx, vy, heading=None):
    x = x0 + vx * TIMES
    y = y0 + vy * TIMES
    h = np.full(T, np.arctan2(vy, vx) if heading is None else heading)
    return np.stack([x, y, h, np.full(T, float(vx)), np.full(T, float(vy))], -1)


def default_agents() -> Dict[str, Tuple[int, np.ndarray, np.ndarray]]:
    """id -> (type, states [T, 5], valid [T]) in the untransformed world."""
    ones = np.ones(T, dtype=bool)
    nanny = _track(-20.0, 3.5, 10.0, 0.0)
    nanny[5, AgentIndex.X] = np.nan  # a valid past step holding NaN
    gone = np.zeros(T, dtype=bool)
    gone[:10] = True
    return {
        "car_a": (AgentType.VEHICLE, _track(20.0, 0.0, 8.0, 0.0), ones),
        "ped": (AgentType.PEDESTRIAN, _track(30.0, -5.0, 0.0, 1.5), ones),
        "parked": (AgentType.VEHICLE, _track(60.0, 3.5, 0.0, 0.0, heading=0.0), ones),
        "far": (AgentType.VEHICLE, _track(500.0, 0.0, 10.0, 0.0), ones),
        "nanny": (AgentType.BICYCLE, nanny, ones),
        "gone": (AgentType.VEHICLE, _track(-5.0, 3.5, 5.0, 0.0), gone),
    }


def make_log(
    theta: float = 0.0,
    shift: Tuple[float, float] = (0.0, 0.0),
    agents: Optional[Dict[str, Tuple[int, np.ndarray, np.ndarray]]] = None,
    agent_order: Optional[Sequence[str]] = None,
    lane_order: Sequence[int] = (0, 1, 2, 3),
    with_crosswalk: bool = True,
    road_map: Optional[RoadMap] = None,
) -> ScenarioLog:
    tf, rot = _rigid(theta, shift)
    agents = default_agents() if agents is None else agents
    ids = list(agents) if agent_order is None else list(agent_order)
    ego = np.zeros((T, EgoIndex.SIZE))
    ego[:, EgoIndex.X] = 10.0 * TIMES
    ego[:, EgoIndex.VX] = 10.0
    ego[:, :2] = tf(ego[:, :2])
    ego[:, EgoIndex.HEADING] = theta
    if ids:
        states = np.stack([agents[i][1] for i in ids]).copy()
        valid = np.stack([agents[i][2] for i in ids])
        states[..., :2] = tf(states[..., :2])
        states[..., AgentIndex.HEADING] += theta
        states[..., 3:5] = states[..., 3:5] @ rot.T
        tracks = AgentTracks(np.array(ids, dtype=object), [agents[i][0] for i in ids], np.tile([4.5, 2.0], (len(ids), 1)), states, valid)
    else:
        tracks = AgentTracks.empty(T)
    # ScenarioLog rejects non-finite valid agent states, so a NaN-carrying track is checked via the scene
    finite_tracks = AgentTracks(tracks.ids, tracks.types, tracks.sizes, np.nan_to_num(tracks.states), tracks.valid)
    lights = TrafficLights(("C0",), np.full((T, 1), int(TrafficLightStatus.RED)))
    rmap = make_map(tf, lane_order, with_crosswalk) if road_map is None else road_map
    log = ScenarioLog(
        scenario_id="test/0",
        scenario_type="test",
        map=rmap,
        route_roadblock_ids=("RB0", "RC0") if "RC0" in rmap.roadblocks else ("RB0",),
        mission_goal=np.zeros(3),
        ego=ego,
        agents=finite_tracks,
        traffic_lights=lights,
        num_iterations=1,
    )
    object.__setattr__(log, "agents", tracks)  # restore the NaN for the builder to see
    return log


def scene_and_future(log: ScenarioLog, spec: FeatureSpec):
    return log.scene_at(0), log.future_ego(0, spec.num_future), log.future_agents(0, spec.num_future)


SPEC = FeatureSpec(num_agents=8, num_polylines=40)


def full_sample(log: ScenarioLog, spec: FeatureSpec = SPEC, cache: Optional[MapSegmentCache] = None) -> Dict[str, np.ndarray]:
    scene, fe, fa = scene_and_future(log, spec)
    feats = build_features(scene, spec, segment_cache=cache)
    feats.update(build_targets(scene, fe, fa, feats, spec))
    return feats


# ---------------------------------------------------------------------------------------------
# tests
# ---------------------------------------------------------------------------------------------


def test_shapes_dtypes_and_finiteness():
    spec = SPEC
    s = full_sample(make_log(), spec)
    a, h, f, p, q = spec.num_agents, spec.num_history, spec.num_future, spec.num_polylines, spec.points_per_polyline
    expected = {
        "agent_history": ((a, h, AGENT_FEATURES), np.float32),
        "agent_history_mask": ((a, h), np.bool_),
        "agent_type": ((a,), np.int64),
        "agent_mask": ((a,), np.bool_),
        "map_points": ((p, q, MAP_POINT_FEATURES), np.float32),
        "map_points_mask": ((p, q), np.bool_),
        "map_mask": ((p,), np.bool_),
        "map_type": ((p,), np.int64),
        "map_on_route": ((p,), np.bool_),
        "map_traffic_light": ((p,), np.int64),
        "map_speed_limit": ((p,), np.float32),
        "map_has_speed_limit": ((p,), np.bool_),
        "agent_future": ((a, f, TARGET_FEATURES), np.float32),
        "agent_future_mask": ((a, f), np.bool_),
        "topo_agent": ((a, a), np.float32),
        "topo_map": ((a, p), np.float32),
        "ego_pose": ((3,), np.float64),
    }
    assert set(s) == set(expected)
    for key, (shape, dtype) in expected.items():
        assert s[key].shape == shape, key
        assert s[key].dtype == dtype, key
        if s[key].dtype.kind == "f":
            assert np.isfinite(s[key]).all(), key


def test_ego_slot_only_present_and_agent_selection():
    s = full_sample(make_log())
    h = SPEC.num_history
    assert s["agent_type"][0] == AgentCategory.EGO
    assert s["agent_history_mask"][0].tolist() == [False] * (h - 1) + [True]
    assert np.all(s["agent_history"][0, : h - 1] == 0)
    np.testing.assert_allclose(s["agent_history"][0, -1], [0, 0, 1, 0, 10, 0, PACIFICA.length, PACIFICA.width], atol=1e-6)
    # present distances from ego (0, 0): car_a 20, nanny 20 -> tie by id, ped ~30.4, parked ~60.1
    # 'far' is outside the radius, 'gone' is not valid at the present
    x = s["agent_history"][:, -1, 0]
    assert s["agent_mask"].tolist() == [True] * 5 + [False] * 3
    np.testing.assert_allclose(x[1:5], [20.0, -20.0, 30.0, 60.0], atol=1e-5)
    assert s["agent_type"][1:5].tolist() == [AgentCategory.VEHICLE, AgentCategory.BICYCLE, AgentCategory.PEDESTRIAN, AgentCategory.VEHICLE]


def test_agent_history_in_ego_frame_and_nan_step_masked():
    s = full_sample(make_log(theta=0.7, shift=(1000.0, -300.0)))
    car = s["agent_history"][1]  # car_a: 8 m/s along ego's heading, 20 m ahead at present
    np.testing.assert_allclose(car[:, 0], 20.0 + 8.0 * TIMES[: HISTORY + 1], atol=1e-4)
    np.testing.assert_allclose(car[:, 1], 0.0, atol=1e-4)
    np.testing.assert_allclose(car[:, 2:6], np.tile([1.0, 0.0, 8.0, 0.0], (HISTORY + 1, 1)), atol=1e-5)
    np.testing.assert_allclose(car[:, 6:8], np.tile([4.5, 2.0], (HISTORY + 1, 1)))
    nanny_mask = s["agent_history_mask"][2]
    assert not nanny_mask[5] and nanny_mask.sum() == HISTORY
    assert np.all(s["agent_history"][2, 5] == 0)


def test_padding_slots_are_zero_and_masked():
    s = full_sample(make_log())
    am, pm = s["agent_mask"], s["map_mask"]
    assert not s["agent_history_mask"][~am].any() and np.all(s["agent_history"][~am] == 0)
    assert not s["agent_future_mask"][~am].any() and np.all(s["agent_future"][~am] == 0)
    assert np.all(s["topo_agent"][~am] == 0) and np.all(s["topo_agent"][:, ~am] == 0)
    assert not s["map_points_mask"][~pm].any() and np.all(s["map_points"][~pm] == 0)
    assert np.all(s["topo_map"][:, ~pm] == 0)
    assert np.all(s["map_traffic_light"][~pm] == TrafficLightStatus.UNKNOWN)
    assert np.all(s["agent_history"][~s["agent_history_mask"]] == 0)


def test_map_polylines_attributes_and_order():
    spec = FeatureSpec(num_agents=8, num_polylines=60, map_radius=100.0)
    s = full_sample(make_log(), spec)
    n = int(s["map_mask"].sum())
    pts = s["map_points"][:n]
    nearest = np.sqrt((pts[..., :2] ** 2).sum(-1)).min(-1)
    assert np.all(np.diff(nearest) >= -1e-6) and nearest.max() <= 100.0 + 1e-6
    lengths = np.linalg.norm(np.diff(pts[..., :2], axis=1), axis=-1).sum(-1)
    assert lengths.max() <= spec.polyline_length + 1e-4
    types = s["map_type"][:n]
    is_cw = types == PolylineType.CROSSWALK
    assert is_cw.sum() == 1
    cw = pts[is_cw][0]
    np.testing.assert_allclose(cw[[0, -1], :2], [[30.0, -2.0], [30.0, 6.0]], atol=1e-6)  # long axis
    # L0 pieces (y = 0): on route, speed limit 15; L1 (y = 3.5): on route, unknown speed limit
    on_l0 = (np.abs(pts[..., 1]).max(-1) < 1e-6) & ~is_cw
    on_l1 = (np.abs(pts[..., 1] - 3.5).max(-1) < 1e-6) & ~is_cw
    on_l2 = np.abs(pts[..., 1] + 40.0).max(-1) < 1e-6
    assert on_l0.sum() > 0 and on_l1.sum() > 0 and on_l2.sum() > 0
    assert np.all(s["map_on_route"][:n][on_l0 | on_l1]) and not np.any(s["map_on_route"][:n][on_l2 | is_cw])
    np.testing.assert_allclose(s["map_speed_limit"][:n][on_l0], 15.0)
    assert np.all(s["map_has_speed_limit"][:n][on_l0]) and not np.any(s["map_has_speed_limit"][:n][on_l1])
    assert np.all(types[on_l0 | on_l1 | on_l2] == PolylineType.LANE)
    assert np.all(s["map_traffic_light"][:n][~is_cw] == TrafficLightStatus.UNKNOWN)  # C0 is 150 m away
    # headings: lanes run along +x
    np.testing.assert_allclose(pts[on_l0][..., 2:], np.tile([1.0, 0.0], pts[on_l0].shape[:2] + (1,)), atol=1e-6)


def test_connector_type_and_traffic_light():
    log = make_log()
    scene = log.scene_at(0)
    ego = scene.ego_history.copy()
    ego[:, EgoIndex.X] += 150.0  # ego near the connector
    moved = type(scene)(scene.scenario_id, 0, 0.0, scene.map, scene.route_roadblock_ids, scene.mission_goal, ego, scene.agents, scene.traffic_lights)
    s = build_features(moved, SPEC)
    conn = s["map_type"] == PolylineType.LANE_CONNECTOR
    assert conn.sum() == 2  # 22.4 m long: two equal pieces of 11.2 m
    assert np.all(s["map_traffic_light"][conn] == TrafficLightStatus.RED) and s["map_on_route"][conn].all()
    assert np.all(s["map_traffic_light"][~conn] == TrafficLightStatus.UNKNOWN)


def test_nearest_polylines_kept_when_capped():
    small = FeatureSpec(num_agents=8, num_polylines=5)
    big = FeatureSpec(num_agents=8, num_polylines=100)
    scene = make_log().scene_at(0)
    s_small, s_big = build_features(scene, small), build_features(scene, big)
    assert s_small["map_mask"].all()
    np.testing.assert_array_equal(s_small["map_points"], s_big["map_points"][:5])


@pytest.mark.parametrize("theta, shift", [(0.9, (2500.0, -700.0)), (-2.4, (-31.0, 12.5)), (np.pi, (0.0, 0.0))])
def test_rigid_motion_of_whole_scene_leaves_features_unchanged(theta, shift):
    base = full_sample(make_log())
    moved = full_sample(make_log(theta=theta, shift=shift))
    for key in base:
        if key == "ego_pose":
            continue
        if base[key].dtype.kind == "f":
            np.testing.assert_allclose(moved[key], base[key], atol=2e-4, err_msg=key)
        else:
            np.testing.assert_array_equal(moved[key], base[key], err_msg=key)


def test_order_of_tracks_and_lanes_does_not_matter():
    base = full_sample(make_log())
    ids = list(default_agents())[::-1]
    other = full_sample(make_log(agent_order=ids, lane_order=(3, 2, 1, 0)))
    for key in base:
        np.testing.assert_array_equal(other[key], base[key], err_msg=key)


def test_equal_distance_ties_go_to_track_id():
    agents = {
        "b": (AgentType.VEHICLE, _track(0.0, 10.0, 0.0, 0.0, heading=0.0), np.ones(T, bool)),
        "a": (AgentType.PEDESTRIAN, _track(0.0, -10.0, 0.0, 0.0, heading=0.0), np.ones(T, bool)),
    }
    s = build_features(make_log(agents=agents).scene_at(0), SPEC)
    assert s["agent_type"][1:3].tolist() == [AgentCategory.PEDESTRIAN, AgentCategory.VEHICLE]


def test_empty_map_and_no_agents_give_finite_masked_features():
    # a map with one far-away lane only (a route needs a roadblock): nothing within the radius
    tf, _ = _rigid(0.0, (0.0, 0.0))
    far_lane = _lane("L9", "RB0", np.array([[5000.0, 0.0], [5100.0, 0.0]]), tf)
    rmap = RoadMap("far", [far_lane], [Roadblock("RB0", ("L9",))])
    log = make_log(agents={}, road_map=rmap)
    s = full_sample(log)
    assert not s["map_mask"].any() and not s["map_points_mask"].any()
    assert s["agent_mask"].tolist() == [True] + [False] * (SPEC.num_agents - 1)
    for key, value in s.items():
        if value.dtype.kind == "f":
            assert np.isfinite(value).all(), key
    assert s["agent_future_mask"][0].all() and not s["agent_future_mask"][1:].any()
    assert not s["topo_agent"].any()


def test_truly_empty_map():
    rmap = RoadMap("empty", [], [])
    scene = make_log().scene_at(0)
    scene = type(scene)(scene.scenario_id, 0, 0.0, rmap, (), scene.mission_goal, scene.ego_history, scene.agents, {})
    s = build_features(scene, SPEC)
    assert not s["map_mask"].any() and np.all(s["map_points"] == 0)


def test_all_invalid_track_and_bad_size_are_dropped():
    agents = default_agents()
    never = np.zeros(T, bool)
    agents["ghost"] = (AgentType.VEHICLE, np.full((T, 5), np.nan), never)
    s_ref = build_features(make_log().scene_at(0), SPEC)
    s = build_features(make_log(agents=agents).scene_at(0), SPEC)
    for key in s_ref:
        np.testing.assert_array_equal(s[key], s_ref[key], err_msg=key)
    log = make_log()
    scene = log.scene_at(0)
    tr = scene.agents
    sizes = tr.sizes.copy()
    sizes[list(tr.ids).index("car_a")] = [np.inf, 2.0]
    bad = AgentTracks(tr.ids, tr.types, sizes, tr.states, tr.valid)
    scene = type(scene)(
        scene.scenario_id, 0, 0.0, scene.map, scene.route_roadblock_ids, scene.mission_goal, scene.ego_history, bad, scene.traffic_lights
    )
    s_bad = build_features(scene, SPEC)
    assert s_bad["agent_mask"].sum() == s_ref["agent_mask"].sum() - 1
    assert np.isfinite(s_bad["agent_history"]).all()


def test_non_finite_ego_raises_naming_the_field():
    scene = make_log().scene_at(0)
    ego = scene.ego_history.copy()
    ego[-1, EgoIndex.HEADING] = np.nan
    scene = type(scene)(scene.scenario_id, 0, 0.0, scene.map, scene.route_roadblock_ids, scene.mission_goal, ego, scene.agents, scene.traffic_lights)
    with pytest.raises(FeatureError, match="ego_history"):
        build_features(scene, SPEC)


def test_short_history_is_front_padded():
    scene = make_log().scene_at(0)
    short = type(scene)(
        scene.scenario_id,
        0,
        0.0,
        scene.map,
        scene.route_roadblock_ids,
        scene.mission_goal,
        scene.ego_history[-5:],
        scene.agents.slice_time(HISTORY - 4, HISTORY + 1),
        scene.traffic_lights,
    )
    s = build_features(short, SPEC)
    full = build_features(scene, SPEC)
    assert not s["agent_history_mask"][1:, :-5].any()
    np.testing.assert_array_equal(s["agent_history"][:, -5:], full["agent_history"][:, -5:])


def test_segmentation_is_cached_per_map_object():
    cache = MapSegmentCache()
    log = make_log()
    full_sample(log, cache=cache)
    first = cache.get(log.map, SPEC.polyline_length, SPEC.points_per_polyline)
    full_sample(log, cache=cache)
    assert cache.get(log.map, SPEC.polyline_length, SPEC.points_per_polyline) is first
    assert len(cache) == 1
    other = cache.get(log.map, 10.0, SPEC.points_per_polyline)
    assert other is not first and other.num_segments > first.num_segments


def test_crosswalk_axis_is_intrinsic():
    outline = np.array([[28.0, -2.0], [32.0, -2.0], [32.0, 6.0], [28.0, 6.0]])
    np.testing.assert_allclose(crosswalk_axis(outline), [[30.0, -2.0], [30.0, 6.0]], atol=1e-9)
    np.testing.assert_allclose(crosswalk_axis(outline[[2, 3, 0, 1]]), [[30.0, 6.0], [30.0, -2.0]], atol=1e-9)


def test_targets_and_labels():
    s = full_sample(make_log(theta=0.3, shift=(50.0, 50.0)))
    fut = s["agent_future"]
    np.testing.assert_allclose(fut[0, :, 0], 10.0 * TIMES[HISTORY + 1 :], atol=1e-4)  # ego rear axle
    np.testing.assert_allclose(fut[0, :, 1:], 0.0, atol=1e-5)
    np.testing.assert_allclose(fut[1, :, 0], 20.0 + 8.0 * TIMES[HISTORY + 1 :], atol=1e-4)  # car_a centre
    assert s["agent_future_mask"][:5].all()
    # slots: 0 ego, 1 car_a, 2 nanny, 3 ped, 4 parked. The pedestrian walks across ego's path
    # ~4 m from it: both see a crossing. car_a stays ahead on ego's line: no crossing.
    topo = s["topo_agent"]
    assert topo[0, 3] == 1 and topo[3, 0] == 1
    assert topo[0, 1] == 0 and topo[1, 0] == 0
    assert np.all(topo[4] == 0)  # parked does not move
    assert np.all(np.diag(topo) == 0)
    # ego drives on an L0 piece; the parked car sits on L1
    pts = s["map_points"]
    on_l0 = (np.abs(pts[..., 1]).max(-1) < 1e-3) & (s["map_type"] == PolylineType.LANE) & s["map_mask"]
    on_l1 = (np.abs(pts[..., 1] - 3.5).max(-1) < 1e-3) & (s["map_type"] == PolylineType.LANE) & s["map_mask"]
    assert s["topo_map"][0][on_l0].any() and not s["topo_map"][0][on_l1].any()
    assert s["topo_map"][4][on_l1].sum() >= 1 and not s["topo_map"][4][on_l0].any()


def test_targets_reject_features_of_another_scene():
    log = make_log()
    scene, fe, fa = scene_and_future(log, SPEC)
    feats = build_features(make_log(agents={}).scene_at(0), SPEC)
    with pytest.raises(FeatureError, match="agent_mask"):
        build_targets(scene, fe, fa, feats, SPEC)


def test_targets_reject_features_of_a_shifted_scene():
    log = make_log()
    scene, fe, fa = scene_and_future(log, SPEC)
    agents = default_agents()
    agents["car_a"][1][:, AgentIndex.X] += 2.0  # same agents, car_a elsewhere
    feats = build_features(make_log(agents=agents).scene_at(0), SPEC)
    with pytest.raises(FeatureError, match="agent_history"):
        build_targets(scene, fe, fa, feats, SPEC)


def test_short_future_is_masked():
    log = make_log()
    scene, fe, fa = scene_and_future(log, SPEC)
    feats = build_features(scene, SPEC)
    t = build_targets(scene, fe[:30], fa.slice_time(0, 30), feats, SPEC)
    assert t["agent_future_mask"][0, :30].all() and not t["agent_future_mask"][:, 30:].any()


def test_build_sample_matches_parts():
    log = make_log()
    spec = FeatureSpec(num_agents=6, num_polylines=30)
    s = build_sample(log, 0, spec)
    parts = full_sample(log, spec)
    assert set(s) == set(parts)
    for key in s:
        np.testing.assert_array_equal(s[key], parts[key], err_msg=key)


def test_collate_trims_and_types():
    spec = FeatureSpec(num_agents=8, num_polylines=60)
    s1 = full_sample(make_log(), spec)
    s2 = full_sample(make_log(agents={}), spec)
    batch = collate_samples([s1, s2])
    a_used = int(s1["agent_mask"].sum())
    p_used = max(int(s1["map_mask"].sum()), int(s2["map_mask"].sum()))
    assert p_used < spec.num_polylines and a_used < spec.num_agents
    assert batch["agent_history"].shape == (2, a_used, spec.num_history, AGENT_FEATURES)
    assert batch["map_points"].shape == (2, p_used, spec.points_per_polyline, MAP_POINT_FEATURES)
    assert batch["topo_agent"].shape == (2, a_used, a_used)
    assert batch["topo_map"].shape == (2, a_used, p_used)
    assert batch["agent_future"].shape == (2, a_used, spec.num_future, TARGET_FEATURES)
    assert batch["map_points"].dtype == torch.float32 and batch["map_mask"].dtype == torch.bool
    assert batch["map_type"].dtype == torch.int64 and batch["ego_pose"].dtype == torch.float64
    assert batch["agent_mask"][1].sum() == 1 and batch["agent_mask"][0].all()
    np.testing.assert_array_equal(batch["map_points"][0].numpy(), s1["map_points"][:p_used])
    np.testing.assert_array_equal(batch["topo_map"][0].numpy(), s1["topo_map"][:a_used, :p_used])
    assert int(batch["map_mask"].sum()) == int(s1["map_mask"].sum() + s2["map_mask"].sum())


def test_collate_rejects_mismatched_samples():
    s = full_sample(make_log())
    broken = dict(s)
    del broken["topo_map"]
    with pytest.raises(CollateError, match="keys"):
        collate_samples([s, broken])
    reshaped = dict(s)
    reshaped["map_points"] = s["map_points"][:3]
    with pytest.raises(CollateError, match="map_points"):
        collate_samples([s, reshaped])
    with pytest.raises(CollateError):
        collate_samples([])


@pytest.mark.slow
@pytest.mark.skipif(importlib.util.find_spec("betop_planner.scenarios.generator") is None, reason="scenario generator not present")
def test_generated_scenario_builds_samples():
    from betop_planner.scenarios import generator

    types = getattr(generator, "SCENARIO_TYPES", None)
    kind = sorted(types)[0] if types else "unprotected_left_turn"
    log = generator.generate(kind, 0)
    samples = [build_sample(log, it, FeatureSpec()) for it in (0, log.num_iterations // 2)]
    batch = collate_samples(samples)
    assert batch["agent_mask"][:, 0].all() and batch["map_mask"].any()
    for key, value in batch.items():
        if value.is_floating_point():
            assert torch.isfinite(value).all(), key
