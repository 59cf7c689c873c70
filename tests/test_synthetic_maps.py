"""Synthetic maps, reference paths and conflict zones."""

from __future__ import annotations

import numpy as np
import pytest

from betop_planner.maps.map_model import MapError, RoadMap
from betop_planner.scenarios import maps as M
from betop_planner.scenarios.conflicts import find_conflicts
from betop_planner.scenarios.paths import build_path, project_onto_samples


def _all_maps():
    return {
        "straight": M.straight_road(M.StraightRoadConfig(num_forward=2, num_backward=2, crosswalk_x=100.0)),
        "lane_drop": M.straight_road(M.StraightRoadConfig(num_forward=2, drop_forward_lane_at_segment=2)),
        "intersection": M.intersection(M.IntersectionConfig(lanes_per_direction=2, traffic_lights=True, crosswalks=True)),
        "t_junction": M.intersection(M.IntersectionConfig(arms=(0, 1, 2), stop_signs=(1,))),
        "on_ramp": M.on_ramp_merge(M.OnRampConfig()),
    }


MAPS = _all_maps()


@pytest.mark.parametrize("name", sorted(MAPS))
def test_successors_start_where_predecessors_end(name: str) -> None:
    road: RoadMap = MAPS[name]
    for lane in road.lanes.values():
        for succ in lane.successors:
            gap = np.linalg.norm(lane.centerline[-1] - road.lane(succ).centerline[0])
            assert gap < 1e-6, f"{lane.id} -> {succ} leaves a gap of {gap}"
            assert lane.id in road.lane(succ).predecessors


@pytest.mark.parametrize("name", sorted(MAPS))
def test_neighbours_share_boundaries_and_area_is_connected(name: str) -> None:
    road = MAPS[name]
    for lane in road.lanes.values():
        if lane.right_neighbor is not None:
            right = road.lane(lane.right_neighbor)
            assert right.left_neighbor == lane.id
            np.testing.assert_allclose(lane.right_boundary, right.left_boundary, atol=1e-9)
    assert road.drivable_area.geom_type == "Polygon", "drivable area must be one connected region"


@pytest.mark.parametrize("name", sorted(MAPS))
def test_sampling_width_and_speed_limits(name: str) -> None:
    road = MAPS[name]
    for lane in road.lanes.values():
        spacing = np.linalg.norm(np.diff(lane.centerline, axis=0), axis=1)
        assert spacing.max() <= 1.0 + 1e-6, lane.id
        assert abs(lane.width - M.LANE_WIDTH) < 0.15, (lane.id, lane.width)
        assert 13.0 <= lane.speed_limit <= 17.9


def test_intersection_topology() -> None:
    road = M.intersection(M.IntersectionConfig(traffic_lights=True))
    connectors = [ln for ln in road.lanes.values() if ln.is_connector]
    assert len(connectors) == 12  # 4 approaches x (straight, left, right), one lane each
    assert all(c.has_traffic_light for c in connectors)
    assert len(road.stop_lines) == 12
    # arm 1 drives north; its left turn leaves westbound through arm 0
    assert road.route_roadblocks("in_1", "out_0") == ["in_1", "junction_1_left", "out_0"]
    left = road.lane(M.connector_lane_id(1, "left", 0))
    heading_change = np.arctan2(*np.diff(left.centerline[-2:], axis=0)[0][::-1]) - np.pi / 2
    assert abs(heading_change - np.pi / 2) < 0.1
    t_road = MAPS["t_junction"]
    assert M.connector_lane_id(1, "right", 0) in t_road.lanes  # north arm missing: no straight from 1
    assert M.connector_lane_id(1, "straight", 0) not in t_road.lanes
    assert {s.kind for s in t_road.stop_lines.values()} == {"stop_sign"}


def test_on_ramp_joins_rightmost_lane() -> None:
    road = MAPS["on_ramp"]
    ramp = road.lane(f"{M.MERGE_RB}_ramp")
    assert ramp.successors == (f"{M.MAIN_AFTER}_1",)
    assert set(road.lane(f"{M.MAIN_AFTER}_1").predecessors) == {f"{M.MERGE_RB}_1", f"{M.MERGE_RB}_ramp"}


def test_bad_map_configs_raise() -> None:
    with pytest.raises(MapError, match="arms"):
        M.IntersectionConfig(arms=(0, 1))
    with pytest.raises(MapError, match="drop_forward_lane_at_segment"):
        M.StraightRoadConfig(num_forward=1, drop_forward_lane_at_segment=2)
    with pytest.raises(MapError, match="movement"):
        M.movement_exit_arm(0, "u_turn")


def test_path_controls_and_limits() -> None:
    road = M.intersection(M.IntersectionConfig(traffic_lights=True))
    lanes = ("in_1_0", M.connector_lane_id(1, "left", 0), "out_0_0")
    path = build_path(road, lanes)
    assert np.all(np.diff(path.stations) > 0)
    assert len(path.controls) == 1 and path.controls[0].kind == "traffic_light"
    assert abs(path.controls[0].station - road.lane("in_1_0").length) < 1.0
    # slower through the turn than on the straight
    turn = path.curve_speed[int(path.controls[0].station) + 8]
    assert turn < 8.0 < path.curve_speed[50]
    with pytest.raises(MapError, match="successor"):
        build_path(road, ("in_1_0", "out_0_0"))


def test_project_onto_samples_known_answer() -> None:
    xs = np.arange(0.0, 20.0)
    pts = np.stack([xs, np.zeros_like(xs)], -1)[None]  # [1, K, 2]
    station, lateral, heading, _ = project_onto_samples(pts, np.zeros((1, 20)), xs[None], np.array([[[5.3, 2.0], [7.0, -1.5]]]))
    np.testing.assert_allclose(station, [[5.3, 7.0]])
    np.testing.assert_allclose(lateral, [[2.0, -1.5]])


def test_conflict_zones() -> None:
    road = M.intersection(M.IntersectionConfig())
    north = build_path(road, ("in_1_0", M.connector_lane_id(1, "straight", 0), "out_3_0"))
    east = build_path(road, ("in_0_0", M.connector_lane_id(0, "straight", 0), "out_2_0"))
    west = build_path(road, ("in_2_0", M.connector_lane_id(2, "straight", 0), "out_0_0"))
    north_left = build_path(road, ("in_1_0", M.connector_lane_id(1, "left", 0), "out_0_0"))
    zones = find_conflicts(north, east, 2.8)
    assert len(zones) == 1 and zones[0].kind == "cross"
    # north-bound path crosses the east-bound lane (at y = -1.75) around its station 298 + 9
    centre = road.lane("in_1_0").length + M.IntersectionConfig().stop_distance
    assert zones[0].start_a < centre - 1.75 < zones[0].end_a
    assert find_conflicts(east, west, 2.8) == []  # opposite directions side by side
    assert find_conflicts(north, north_left, 2.8) == []  # shared start, then diverging
    merge = find_conflicts(north_left, west, 2.8)
    assert [z.kind for z in merge] == ["merge"]  # both end up in out_0_0
    ramp_road = MAPS["on_ramp"]
    ramp = build_path(ramp_road, (f"{M.RAMP_RB}_0", f"{M.MERGE_RB}_ramp", f"{M.MAIN_AFTER}_1"))
    main = build_path(ramp_road, (f"{M.MAIN_BEFORE}_1", f"{M.MERGE_RB}_1", f"{M.MAIN_AFTER}_1"))
    zones = find_conflicts(ramp, main, 2.8)
    assert [z.kind for z in zones] == ["merge"]
    merge_start = ramp_road.lane(f"{M.MAIN_BEFORE}_1").length
    merge_end = merge_start + ramp_road.lane(f"{M.MERGE_RB}_1").length
    # the ramp touches the main lane inside the merge area and has joined it by its end
    assert merge_start < zones[0].start_b < zones[0].end_b <= merge_end + 1.0


def test_bridged_map_cuts_direct_links_as_the_maps_db_does() -> None:
    """Each lane -> lane link becomes head + bridge connector (the progress metric's lane graph):
    the pieces keep the lane's length and ends, the bridge links predecessor head to successor, and
    a map without direct links is its own bridged map."""
    from betop_planner.maps.bridges import BRIDGE_LENGTH, BRIDGE_SUFFIX, bridged_map

    road = MAPS["straight"]
    bridged = bridged_map(road)
    assert bridged_map(road) is bridged  # cached
    bridges = [ln for ln in bridged.lanes.values() if BRIDGE_SUFFIX in ln.id]
    direct = [(a.id, s) for a in road.lanes.values() for s in a.successors if road.lanes[s].is_connector == a.is_connector]
    assert direct and len(bridges) == len(direct)
    for b in bridges:
        src, dst = b.predecessors[0], b.successors[0]
        head, orig = bridged.lanes[src], road.lanes[src]
        assert b.is_connector and abs(b.length - min(BRIDGE_LENGTH, orig.length / 2)) < 1e-6
        assert abs(head.length + b.length - orig.length) < 1e-6
        np.testing.assert_allclose(head.centerline[-1], b.centerline[0], atol=1e-9)
        np.testing.assert_allclose(b.centerline[-1], orig.centerline[-1], atol=1e-9)
        assert b.id in head.successors and dst not in head.successors and b.id in bridged.lanes[dst].predecessors
        assert b.roadblock_id in bridged.roadblocks and bridged.roadblocks[b.roadblock_id].is_connector
    plain = MAPS["intersection"]
    assert not any(plain.lanes[s].is_connector == a.is_connector for a in plain.lanes.values() for s in a.successors)
    assert bridged_map(plain) is plain
