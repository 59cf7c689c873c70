import numpy as np
import pytest

from betop_planner.common.state import AgentIndex, AgentType, EgoIndex, TrafficLightStatus
from betop_planner.maps import Lane, Roadblock, RoadMap, StopLine
from betop_planner.maps.map_model import MapError
from betop_planner.scene import AgentTracks, ScenarioLog, SceneError, TrafficLights


def _lane(lane_id, rb, start, end, **kw):
    c = np.linspace(start, end, 11)
    d = np.asarray(end, float) - np.asarray(start, float)
    n = np.array([-d[1], d[0]]) / np.linalg.norm(d) * 1.75
    return Lane(lane_id, rb, c, c + n, c - n, **kw)


def _fork_map():
    """rb_a -> (connector straight | connector to a side road) -> rb_b / rb_c."""
    lanes = [
        _lane("a", "rb_a", (0, 0), (50, 0), speed_limit=15.0, successors=("ab", "ac")),
        _lane("ab", "rbc_ab", (50, 0), (60, 0), speed_limit=15.0, predecessors=("a",), successors=("b",), is_connector=True, has_traffic_light=True),
        _lane("ac", "rbc_ac", (50, 0), (60, 10), speed_limit=10.0, predecessors=("a",), successors=("c",), is_connector=True),
        _lane("b", "rb_b", (60, 0), (120, 0), speed_limit=15.0, predecessors=("ab",)),
        _lane("c", "rb_c", (60, 10), (60, 70), speed_limit=15.0, predecessors=("ac",)),
    ]
    rbs = [
        Roadblock("rb_a", ("a",), successors=("rbc_ab", "rbc_ac")),
        Roadblock("rbc_ab", ("ab",), is_connector=True, predecessors=("rb_a",), successors=("rb_b",)),
        Roadblock("rbc_ac", ("ac",), is_connector=True, predecessors=("rb_a",), successors=("rb_c",)),
        Roadblock("rb_b", ("b",), predecessors=("rbc_ab",)),
        Roadblock("rb_c", ("c",), predecessors=("rbc_ac",)),
    ]
    stop = StopLine("s1", np.array([[49, -2], [50, -2], [50, 2], [49, 2]]), "ab")
    return RoadMap("fork", lanes, rbs, stop_lines=[stop])


def test_route_search_and_centerline():
    m = _fork_map()
    assert m.route_roadblocks("rb_a", "rb_c") == ["rb_a", "rbc_ac", "rb_c"]
    assert m.route_lane_path(["rb_a", "rbc_ac", "rb_c"], "a") == ["a", "ac", "c"]
    line = m.route_centerline(("rb_a", "rbc_ab", "rb_b"), (10.0, 0.3, 0.0))
    np.testing.assert_allclose(line[-1], [120, 0])
    assert np.all(np.linalg.norm(np.diff(line, axis=0), axis=1) > 1e-6)  # no duplicated junction points
    with pytest.raises(MapError, match="no route"):
        m.route_roadblocks("rb_b", "rb_a")


def test_spatial_queries():
    m = _fork_map()
    inside = m.is_in_drivable_area(np.array([[10, 0], [10, 5], [60, 40]]))
    assert inside.tolist() == [True, False, True]
    assert [ln.id for ln in m.lanes_containing((100, 0.5))] == ["b"]
    assert {ln.id for ln in m.lanes_in_radius((55, 0), 3.0)} >= {"ab", "ac"}
    assert [ln.id for ln in m.lanes_in_radius((55, 0), 3.0, include_connectors=False)] == []
    assert m.nearest_lane((60.0, 40.0, np.pi / 2)).id == "c"
    np.testing.assert_array_equal(m.speed_limit_at([[10, 0], [60, 40], [0, 30]]), [15.0, 15.0, np.nan])


def test_malformed_map_objects_raise_named_errors():
    with pytest.raises(MapError, match="lane 'x' has no centerline"):
        Lane("x", "rb", None, np.zeros((2, 2)), np.zeros((2, 2)))
    with pytest.raises(MapError, match="centerline of map object 'y'"):
        Lane("y", "rb", np.zeros((1, 2)), np.zeros((2, 2)), np.zeros((2, 2)))
    good = _lane("a", "rb", (0, 0), (10, 0))
    with pytest.raises(MapError, match="unknown roadblock"):
        RoadMap("m", [good], [Roadblock("other", ())])
    with pytest.raises(MapError, match="unknown lanes"):
        RoadMap("m", [good], [Roadblock("rb", ("a", "ghost"))])


def _log(m, steps=250):
    ego = np.zeros((steps, EgoIndex.SIZE))
    ego[:, EgoIndex.X] = np.arange(steps) * 0.5
    ego[:, EgoIndex.VX] = 5.0
    states = np.zeros((1, steps, AgentIndex.SIZE))
    states[0, :, AgentIndex.X] = 30 + np.arange(steps) * 0.3
    agents = AgentTracks(np.array(["car"], dtype=object), [AgentType.VEHICLE], [[4.5, 2.0]], states, np.ones((1, steps), bool))
    lights = TrafficLights(("ab",), np.full((steps, 1), TrafficLightStatus.RED))
    return ScenarioLog("fork/0", "fork", m, ("rb_a", "rbc_ab", "rb_b"), ego[-1, :3], ego, agents, lights)


def test_scene_slicing_matches_nuplan_indexing():
    log = _log(_fork_map())
    scene = log.scene_at(0)
    assert scene.ego_history.shape == (21, EgoIndex.SIZE)
    assert scene.agents.num_steps == 21
    np.testing.assert_allclose(scene.ego_state, log.ego[20])
    assert scene.traffic_lights == {"ab": TrafficLightStatus.RED}
    last = log.scene_at(149)
    np.testing.assert_allclose(last.ego_state, log.ego[169])
    assert log.future_ego(149).shape == (80, EgoIndex.SIZE)
    with pytest.raises(SceneError, match="iteration 150"):
        log.scene_at(150)


def test_log_validation_names_the_problem():
    m = _fork_map()
    log = _log(m)
    with pytest.raises(SceneError, match="empty route"):
        ScenarioLog("x", "t", m, (), log.mission_goal, log.ego, log.agents, log.traffic_lights)
    with pytest.raises(MapError, match="no roadblock 'nowhere'"):
        ScenarioLog("x", "t", m, ("nowhere",), log.mission_goal, log.ego, log.agents, log.traffic_lights)
    bad = log.ego.copy()
    bad[5, 0] = np.nan
    with pytest.raises(SceneError, match="non-finite"):
        ScenarioLog("x", "t", m, log.route_roadblock_ids, log.mission_goal, bad, log.agents, log.traffic_lights)
    with pytest.raises(SceneError, match="unique"):
        AgentTracks(np.array(["a", "a"], dtype=object), [0, 0], np.ones((2, 2)), np.zeros((2, 3, 5)), np.ones((2, 3), bool))
    with pytest.raises(SceneError, match="unknown agent types"):
        AgentTracks(np.array(["a"], dtype=object), [42], np.ones((1, 2)), np.zeros((1, 3, 5)), np.ones((1, 3), bool))


def test_validate_route_names_the_problem():
    m = _fork_map()
    assert m.validate_route(["rb_a", "rbc_ab"]) == ("rb_a", "rbc_ab")
    with pytest.raises(MapError, match="empty route \\(planner X\\)"):
        m.validate_route([], "planner X")
    with pytest.raises(MapError, match="no roadblock 'ghost'"):
        m.validate_route(["rb_a", "ghost"])
    empty = RoadMap("m", [_lane("a", "rb", (0, 0), (10, 0))], [Roadblock("rb", ("a",)), Roadblock("void", ())])
    with pytest.raises(MapError, match="holds no lanes"):
        empty.validate_route(["void"])
