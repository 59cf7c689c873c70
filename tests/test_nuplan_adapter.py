"""nuPlan adapter: in-memory maps DB under NuPlanMap, synthetic AbstractScenario, conversions,
the core-planner wrapper inside nuPlan's own Simulation + metric engine, and the Hydra configs.

Every test skips (with the reason) when the nuPlan devkit is not importable.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path
from typing import List

import numpy as np
import pytest

pytest.importorskip("nuplan", reason="nuPlan devkit not installed (see docs/nuplan.md); adapter tests need it")
pytest.importorskip("geopandas", reason="nuPlan devkit runtime dependencies missing (see docs/nuplan.md)")

import shapely  # noqa: E402
from hydra.utils import instantiate  # noqa: E402
from nuplan.common.actor_state.state_representation import Point2D, TimePoint  # noqa: E402
from nuplan.common.maps.maps_datatypes import SemanticMapLayer  # noqa: E402
from nuplan.planning.simulation.history.simulation_history_buffer import SimulationHistoryBuffer  # noqa: E402
from nuplan.planning.simulation.observation.observation_type import DetectionsTracks  # noqa: E402
from nuplan.planning.simulation.planner.abstract_planner import PlannerInitialization, PlannerInput  # noqa: E402
from nuplan.planning.simulation.simulation_time_controller.simulation_iteration import SimulationIteration  # noqa: E402

from betop_planner.common.state import EgoIndex  # noqa: E402
from betop_planner.nuplan.conversions import (  # noqa: E402
    ego_array_to_state,
    ego_state_to_array,
    time_point_of_index,
    trajectory_to_interpolated,
)
from betop_planner.nuplan.plugin.map_api import RoadMapCache, build_road_map  # noqa: E402
from betop_planner.nuplan.plugin.planners import CorePlannerAdapter  # noqa: E402
from betop_planner.nuplan.plugin.simulation_setup import compose_simulation_config, run_in_nuplan  # noqa: E402
from betop_planner.nuplan.world.maps_db import (  # noqa: E402
    REQUIRED_LAYERS,
    InMemoryMapsDB,
    MapLayers,
    MapsDBError,
    build_map_layers,
    nuplan_map_from_road_map,
)
from betop_planner.nuplan.world.scenario import ScenarioAdapterError, SyntheticScenario  # noqa: E402
from betop_planner.nuplan.world.scenario_builder import ScenarioSelectionError, SyntheticScenarioBuilder  # noqa: E402
from betop_planner.planners.interface import AbstractPlanner as CoreAbstractPlanner  # noqa: E402
from betop_planner.planners.interface import Trajectory  # noqa: E402
from betop_planner.planners.registry import available_planners, build_planner, register_planner  # noqa: E402
from betop_planner.scenarios import generate  # noqa: E402

pytestmark = pytest.mark.nuplan

REPO_ROOT = Path(__file__).resolve().parents[1]
MAP_CASES = [("cut_in", 10000), ("unprotected_left_turn", 10000), ("zipper_merge", 10000)]


@pytest.fixture(scope="module")
def logs():
    """:return: (type, seed) -> generated log, shared by the tests of this module."""
    return {ref: generate(*ref) for ref in MAP_CASES}


def _compose(overrides: List[str]):
    """nuPlan's simulation config; our groups resolve through the installed plugin only."""
    return compose_simulation_config(overrides)


# ------------------------------------------------------------------------------------ maps DB
def _points_near_drivable_edge(road_map, num: int = 400, band: float = 0.1, seed: int = 0):
    """Points within ``band`` of the drivable area's edge, on both sides, none closer than 1e-4 m
    (where float noise decides): a surface grown by a few centimetres shows up here."""
    rng = np.random.default_rng(seed)
    edge = road_map.drivable_area.boundary
    along = rng.uniform(0.0, edge.length, size=num)
    base = shapely.get_coordinates(shapely.line_interpolate_point(edge, along))
    offsets = rng.uniform(-band, band, size=(num, 2))
    pts = base + offsets
    dist = shapely.distance(edge, shapely.points(pts))
    return pts[dist > 1e-4]


@pytest.mark.parametrize("ref", MAP_CASES)
def test_drivable_area_matches_road_map(logs, ref) -> None:
    """NuPlanMap.is_in_layer(DRIVABLE_AREA) and the core map rebuilt from NuPlanMap (what a planner
    inside nuPlan sees) agree with RoadMap.is_in_drivable_area, within centimetres of the edge."""
    log = logs[ref]
    road_map = log.map
    nmap, layers = nuplan_map_from_road_map(road_map)
    x0, y0, x1, y1 = road_map.drivable_area.bounds
    rng = np.random.default_rng(0)
    far = rng.uniform([x0 - 5, y0 - 5], [x1 + 5, y1 + 5], size=(200, 2))
    pts = np.concatenate([far, _points_near_drivable_edge(road_map)])
    core = road_map.is_in_drivable_area(pts)
    ours = np.array([nmap.is_in_layer(Point2D(*p), SemanticMapLayer.DRIVABLE_AREA) for p in pts])
    assert core.any() and (~core).any()
    np.testing.assert_array_equal(ours, core)
    rebuilt = build_road_map(nmap, log.ego[20, :2], 1000.0, layers.expand_route(log.route_roadblock_ids))
    np.testing.assert_array_equal(rebuilt.is_in_drivable_area(pts), core)


@pytest.mark.parametrize("ref", MAP_CASES)
def test_lane_queries_match_road_map(logs, ref) -> None:
    """get_one_map_object / get_proximal_map_objects / lane graph agree with the core map."""
    road_map = logs[ref].map
    nmap, layers = nuplan_map_from_road_map(road_map)
    for lane in road_map.lanes.values():
        mid = lane.centerline[len(lane.centerline) // 3]  # inside the lane, away from a bridged tail
        layer = SemanticMapLayer.LANE_CONNECTOR if lane.is_connector else SemanticMapLayer.LANE
        found = {o.id for o in nmap.get_all_map_objects(Point2D(*mid), layer)}
        assert layers.fid(lane.id) in found, lane.id
        if not lane.is_connector:  # a centreline point lies in exactly its own lane
            assert nmap.get_one_map_object(Point2D(*mid), SemanticMapLayer.LANE).id == layers.fid(lane.id)
        obj = nmap.get_map_object(layers.fid(lane.id), layer)
        assert obj.speed_limit_mps == pytest.approx(lane.speed_limit)
        assert layers.core_id_of[obj.get_roadblock_id()].split("@")[0] == lane.roadblock_id
        # successors: through a bridge connector or directly (connector -> lane, lane -> connector)
        succ = set()
        for edge in obj.outgoing_edges:
            core_id = layers.core_id_of[edge.id]
            succ.add(layers.core_id_of[edge.outgoing_edges[0].id] if "__bridge__" in core_id else core_id)
        assert succ == set(lane.successors), lane.id
    center = logs[ref].ego[20, :2]
    for radius in (20.0, 60.0):
        near = nmap.get_proximal_map_objects(Point2D(*center), radius, [SemanticMapLayer.LANE])[SemanticMapLayer.LANE]
        got = {layers.core_id_of[o.id] for o in near}
        inner = {ln.id for ln in road_map.lanes_in_radius(center, radius - 2.0, include_connectors=False)}
        outer = {ln.id for ln in road_map.lanes_in_radius(center, radius + 2.0, include_connectors=False)}
        assert inner <= got <= outer


@pytest.mark.parametrize("ref", MAP_CASES)
def test_route_resolves_and_is_connected(logs, ref) -> None:
    """Every expanded route element is a roadblock or connector and leads to the next one."""
    log = logs[ref]
    nmap, layers = nuplan_map_from_road_map(log.map)
    route = layers.expand_route(log.route_roadblock_ids)
    assert layers.core_route(route) == list(log.route_roadblock_ids)
    objs = [nmap.get_map_object(r, SemanticMapLayer.ROADBLOCK) or nmap.get_map_object(r, SemanticMapLayer.ROADBLOCK_CONNECTOR) for r in route]
    assert all(o is not None for o in objs)
    # a split connector's other (from, to) pairs follow its driven one: all of it is on the route
    owner = {layers.fid_of[g]: rb for rb, groups in layers.connector_groups.items() for g in groups.values()}
    for rb in set(owner.values()) & set(log.route_roadblock_ids):
        assert {layers.fid_of[g] for g in layers.connector_groups[rb].values()} <= set(route), rb
    driven = [o for k, o in enumerate(objs) if k == 0 or owner.get(o.id) is None or owner.get(o.id) != owner.get(objs[k - 1].id)]
    for a, b in zip(driven[:-1], driven[1:]):
        assert b.id in {e.id for e in a.outgoing_edges}, (a.id, b.id)


def test_bad_map_inputs_raise_clear_errors(logs) -> None:
    """Missing layer, unknown map / layer / route roadblock: errors that name the culprit."""
    layers = build_map_layers(logs[("cut_in", 10000)].map)
    broken = MapLayers(layers.map_name, {k: v for k, v in layers.layers.items() if k != "boundaries"}, layers.fid_of, layers.core_id_of)
    with pytest.raises(MapsDBError, match="boundaries"):
        InMemoryMapsDB([broken])
    db = InMemoryMapsDB([layers])
    with pytest.raises(MapsDBError, match="no map 'nowhere'"):
        db.load_vector_layer("nowhere", "lanes_polygons")
    with pytest.raises(MapsDBError, match="no vector layer 'drivable_areas'"):
        db.load_vector_layer(layers.map_name, "drivable_areas")
    with pytest.raises(MapsDBError, match="no_such_roadblock"):
        layers.expand_route(["fwd_0", "no_such_roadblock"])
    assert set(REQUIRED_LAYERS) <= set(db.vector_layer_names(layers.map_name))


@pytest.mark.parametrize("ref", [("pedestrian_crossing", 10000), ("cyclist_alongside", 10000)])
def test_expert_route_crosses_every_bridge(ref) -> None:
    """nuPlan's route extraction, fed the expert's 0.1 s samples, passes through each bridge
    connector: no sample jumps from a lane straight into the next roadblock's lane (a skipped
    connector costs its length in nuPlan's progress metric)."""
    from nuplan.common.maps.abstract_map_objects import LaneConnector
    from nuplan.planning.metrics.utils.route_extractor import get_route

    from betop_planner.nuplan.world.maps_db import BRIDGE_SUFFIX

    log = generate(*ref)
    nmap, layers = nuplan_map_from_road_map(log.map)
    scenario = SyntheticScenario(log, reference=ref)
    centres = np.array([[c.x, c.y] for c in (scenario.get_ego_state_at_iteration(k).center for k in range(log.num_iterations))])
    fastest = np.linalg.norm(np.diff(centres, axis=0), axis=1).max()
    assert fastest >= 1.0  # metres per 0.1 s step: the speeds that jumped over the old 1 m bridges
    # whatever the sampling phase (a closed-loop ego passes a bridge at any offset), no step skips it
    for phase in np.linspace(0.0, 0.9, 10):
        t = np.arange(log.num_iterations - 1) + phase
        xy = np.stack([np.interp(t, np.arange(len(centres)), centres[:, d]) for d in range(2)], -1)
        route = [objs[0] for objs in get_route(scenario.map_api, [Point2D(*p) for p in xy]) if objs]
        ids = [o.id for k, o in enumerate(route) if k == 0 or o.id != route[k - 1].id]
        assert any(BRIDGE_SUFFIX in scenario.map_layers.core_id_of[i] for i in ids), "no bridge crossed"
        objs = {o.id: o for o in route}
        for a, b in zip(ids[:-1], ids[1:]):
            # a lane change stays in its roadblock; lane -> lane across roadblocks skipped a connector
            lanes = not isinstance(objs[a], LaneConnector) and not isinstance(objs[b], LaneConnector)
            assert not lanes or objs[a].get_roadblock_id() == objs[b].get_roadblock_id(), (
                phase,
                scenario.map_layers.core_id_of[a],
                scenario.map_layers.core_id_of[b],
            )


@pytest.mark.parametrize("stop", [60, 140])
def test_progress_along_the_expert_route_counts_bridges_as_nuplan_does(stop) -> None:
    """Ego and the expert pass a parked car in the oncoming lane, against its baselines and across
    the bridge cut at a lane -> lane link; nuPlan's per-frame progress adds what is left of each
    roadblock left, so the bridge's roadblock and the shorter predecessor change both sums. The
    core's progress ratio is nuPlan's on the maps DB's lane graph, whether ego stops in the
    oncoming lane (``stop`` 60) or back in its own (140)."""
    import dataclasses
    from types import SimpleNamespace

    from nuplan.planning.metrics.evaluation_metrics.common.ego_progress_along_expert_route import (
        EgoProgressAlongExpertRouteStatistics,
    )

    from betop_planner.metrics.closed_loop import closed_loop_metrics
    from betop_planner.sim.engine import simulate

    log = generate("parked_vehicle_pass", 42000)
    scenario = SyntheticScenario(log)
    history = simulate(log, build_planner("constant_velocity"))
    k, num = log.num_history, len(history.trajectories)
    # ego follows the expert's path and halts at sample `stop`
    ego = np.array(log.ego[k : k + history.ego.shape[0]], dtype=np.float64)
    ego[stop:] = ego[stop]
    ego[stop:, EgoIndex.VX :] = 0.0
    ours = closed_loop_metrics(dataclasses.replace(history, ego=ego))["ego_progress_along_expert_route"]
    states = [ego_array_to_state(row, time_point_of_index(k + i)) for i, row in enumerate(ego[:num])]
    metric = EgoProgressAlongExpertRouteStatistics("ego_progress_along_expert_route", "Planning")
    stats = metric.compute(SimpleNamespace(extract_ego_state=states, map_api=scenario.map_api), scenario)
    assert 0.1 < ours < 1.0  # neither floor nor saturation hides a difference
    assert abs(stats[0].metric_score - ours) <= 1e-9


# ----------------------------------------------------------------------------- conversions
def test_ego_and_trajectory_round_trip(logs) -> None:
    """Core ego rows survive EgoState and InterpolatedTrajectory conversions exactly."""
    ego = logs[("cut_in", 10000)].ego
    for row in ego[[0, 57, 120]]:
        np.testing.assert_allclose(ego_state_to_array(ego_array_to_state(row, TimePoint(0))), row, atol=1e-9)
    traj = Trajectory(ego[20:101], start_time_s=0.0)
    interp = trajectory_to_interpolated(traj, time_point_of_index(20))
    assert interp.start_time.time_us == time_point_of_index(20).time_us
    assert interp.end_time.time_us == time_point_of_index(100).time_us
    mid = interp.get_state_at_time(TimePoint(time_point_of_index(30).time_us + 50_000))
    np.testing.assert_allclose([mid.rear_axle.x, mid.rear_axle.y], 0.5 * (ego[30, :2] + ego[31, :2]), atol=1e-6)
    bad = ego[20:101].copy()
    bad[7, EgoIndex.VX] = np.nan
    with pytest.raises(ValueError, match=r"non-finite values at steps \[7\]"):
        trajectory_to_interpolated(Trajectory(bad, start_time_s=0.0), time_point_of_index(20))


def test_ego_states_carry_the_steering_yaw_rate(logs) -> None:
    """A scenario's ego state has the kinematic-bicycle yaw rate of its steering angle, so nuPlan's
    bicycle model, holding the steering, keeps the yaw rate instead of jumping to it in one step
    (the jump made a yaw-acceleration spike at step 1 and failed the comfort metric)."""
    from nuplan.planning.simulation.controller.motion_model.kinematic_bicycle import KinematicBicycleModel

    log = logs[("unprotected_left_turn", 10000)]
    scenario = SyntheticScenario(log)
    wheel_base = scenario.ego_vehicle_parameters.wheel_base
    window = log.ego[log.num_history + 1 : log.num_history + log.num_iterations]  # iterations 1 .. I-1
    k = 1 + int(np.argmax(np.abs(window[:, EgoIndex.STEERING] * window[:, EgoIndex.VX])))
    row = log.ego[log.num_history + k]
    assert abs(row[EgoIndex.STEERING]) > 0.02 and row[EgoIndex.VX] > 1.0  # a turn in progress
    state = scenario.get_ego_state_at_iteration(k)
    expected = row[EgoIndex.VX] * math.tan(row[EgoIndex.STEERING]) / wheel_base
    assert state.dynamic_car_state.angular_velocity == pytest.approx(expected, rel=1e-12)
    prev = log.ego[log.num_history + k - 1]
    prev_rate = prev[EgoIndex.VX] * math.tan(prev[EgoIndex.STEERING]) / wheel_base
    assert state.dynamic_car_state.angular_acceleration == pytest.approx((expected - prev_rate) / log.dt, rel=1e-9)
    # hold speed and steering for one step: the yaw acceleration stays near 0 (it was yaw rate / dt)
    held = ego_array_to_state(np.where(np.arange(row.size) == EgoIndex.AX, 0.0, row), state.time_point)
    from nuplan.common.actor_state.dynamic_car_state import DynamicCarState
    from nuplan.common.actor_state.state_representation import StateVector2D

    command = DynamicCarState.build_from_rear_axle(
        held.car_footprint.rear_axle_to_center_dist,
        held.dynamic_car_state.rear_axle_velocity_2d,
        StateVector2D(0.0, 0.0),
        tire_steering_rate=0.0,
    )
    model = KinematicBicycleModel(scenario.ego_vehicle_parameters)
    nxt = model.propagate_state(held, command, TimePoint(int(log.dt * 1e6)))
    assert abs(nxt.dynamic_car_state.angular_acceleration) < 0.05 * abs(expected) / log.dt
    # trajectories carry the same yaw rate on every state
    traj = trajectory_to_interpolated(Trajectory(log.ego[log.num_history + k : log.num_history + k + 81], start_time_s=0.0), state.time_point)
    first = traj.get_sampled_trajectory()[0]
    assert first.dynamic_car_state.angular_velocity == pytest.approx(expected, rel=1e-12)


def _planner_input(scenario: SyntheticScenario, iteration: int) -> PlannerInput:
    """The PlannerInput nuPlan's simulation builds at an iteration (expert past, as at iteration 0)."""
    buffer = SimulationHistoryBuffer.initialize_from_list(
        buffer_size=21,
        ego_states=list(scenario.get_ego_past_trajectory(iteration, 2.0, 20)) + [scenario.get_ego_state_at_iteration(iteration)],
        observations=list(scenario.get_past_tracked_objects(iteration, 2.0, 20)) + [scenario.get_tracked_objects_at_iteration(iteration)],
        sample_interval=scenario.database_interval,
    )
    return PlannerInput(
        iteration=SimulationIteration(scenario.get_time_point(iteration), iteration),
        history=buffer,
        traffic_light_data=list(scenario.get_traffic_light_status_at_iteration(iteration)),
    )


@pytest.mark.parametrize("ref,iteration", [(("unprotected_left_turn", 10000), 0), (("cut_in", 10000), 60)])
def test_scene_from_nuplan_equals_core_scene(logs, ref, iteration) -> None:
    """The adapter's Scene from nuPlan objects equals the core's Scene from the same log."""
    log = logs[ref]
    scenario = SyntheticScenario(log)
    adapter = CorePlannerAdapter("idm")
    adapter.initialize(PlannerInitialization(scenario.get_route_roadblock_ids(), scenario.get_mission_goal(), scenario.map_api))
    ours = adapter._scene(_planner_input(scenario, iteration))
    core = log.scene_at(iteration)
    np.testing.assert_allclose(ours.ego_history, core.ego_history, atol=1e-9)
    np.testing.assert_allclose(ours.mission_goal, core.mission_goal)
    layers = scenario.map_layers
    assert layers.core_route(list(ours.route_roadblock_ids)) == list(core.route_roadblock_ids)
    assert {layers.core_id_of[k]: v for k, v in ours.traffic_lights.items()} == core.traffic_lights
    seen = core.agents.valid.any(axis=1)  # nuPlan only knows agents observed in the window
    core_agents = core.agents.select(seen)
    order = {tok: n for n, tok in enumerate(ours.agents.ids)}
    assert set(order) == set(core_agents.ids)
    idx = np.array([order[i] for i in core_agents.ids])
    np.testing.assert_array_equal(ours.agents.valid[idx], core_agents.valid)
    np.testing.assert_array_equal(ours.agents.types[idx], core_agents.types)
    np.testing.assert_allclose(ours.agents.sizes[idx], core_agents.sizes)
    v = core_agents.valid
    np.testing.assert_allclose(ours.agents.states[idx][v], core_agents.states[v], atol=1e-9)


def test_map_api_region_matches_core_map(logs) -> None:
    """The core map rebuilt from NuPlanMap keeps lanes, drivable area and the route centreline."""
    log = logs[("cut_in", 10000)]
    nmap, layers = nuplan_map_from_road_map(log.map)
    route = layers.expand_route(log.route_roadblock_ids)
    cache = RoadMapCache(radius=400.0)
    region = cache.region(nmap, log.ego[20, :2], route)
    assert cache.region(nmap, log.ego[20, :2] + 1.0, route) is region and cache.num_builds == 1
    rebuilt = region.road_map
    # bridge connectors go back onto the lanes they were cut from: the core map's lanes, one to one
    assert layers.bridges and len(rebuilt.lanes) == len(log.map.lanes)
    assert {layers.core_id_of[lid] for lid in rebuilt.lanes} == set(log.map.lanes)
    for lid, lane in rebuilt.lanes.items():
        core_lane = log.map.lanes[layers.core_id_of[lid]]
        assert lane.length == pytest.approx(core_lane.length, abs=1e-6)
        assert {layers.core_id_of[s] for s in lane.successors} == set(core_lane.successors)
    diff = rebuilt.drivable_area.symmetric_difference(log.map.drivable_area).area
    # the served surface is the core's, buffered once: rebuilt, it is not buffered again (a second
    # 5 cm buffer would leave ~0.05 m x the perimeter)
    assert diff < 1e-4 * log.map.drivable_area.length
    # the merged bridges leave the route (CorePlannerAdapter drops them the same way)
    ours = rebuilt.route_centerline([r for r in route if r in rebuilt.roadblocks], log.ego[20, :3])
    core = log.map.route_centerline(log.route_roadblock_ids, log.ego[20, :3])
    assert shapely.hausdorff_distance(shapely.LineString(ours), shapely.LineString(core)) < 1e-6
    with pytest.raises(ValueError, match="999999"):
        build_road_map(nmap, log.ego[20, :2], 50.0, ["999999"])


# -------------------------------------------------------------------------- planner wrapper
class _RaisingPlanner(CoreAbstractPlanner):
    """A core planner whose every step raises, to exercise the adapter's fallback."""

    def name(self) -> str:
        return "raising"

    def initialize(self, initialization) -> None:
        pass

    def compute_planner_trajectory(self, current_input):
        raise RuntimeError("boom at purpose")


def test_adapter_falls_back_to_braking_and_records_why(logs) -> None:
    """A core planner exception becomes an emergency-brake trajectory plus a report entry."""
    register_planner("_test_raising", lambda **kw: _RaisingPlanner(), overwrite=True)
    scenario = SyntheticScenario(logs[("cut_in", 10000)])
    adapter = CorePlannerAdapter("_test_raising")
    adapter.initialize(PlannerInitialization(scenario.get_route_roadblock_ids(), scenario.get_mission_goal(), scenario.map_api))
    traj = adapter.compute_trajectory(_planner_input(scenario, 0))
    states = traj.get_sampled_trajectory()
    speeds = np.array([s.dynamic_car_state.speed for s in states])
    assert speeds[0] > 1.0 and speeds[-1] < speeds[0] and np.all(np.diff(speeds) <= 1e-9)
    assert (traj.end_time - traj.start_time).time_s >= 8.0 - 1e-6
    assert "boom at purpose" in adapter.fallback_reasons[0]
    report = adapter.generate_planner_report()
    assert report.compute_summary_statistics()["num_fallbacks"] == 1.0
    with pytest.raises(ValueError, match="unknown planner 'nope'"):
        CorePlannerAdapter("nope")


def _run_nuplan_simulation(scenario: SyntheticScenario, experiment: str, output_dir: Path):
    """The wrapped IDM in nuPlan's Simulation, scored by the challenge's metric engine."""
    run = run_in_nuplan(scenario, experiment, "betop_core_idm", output_dir)
    return run.history, run.report, run.planner, run.metrics


@pytest.mark.slow
@pytest.mark.parametrize("experiment", ["closed_loop_nonreactive_agents", "closed_loop_reactive_agents"])
def test_wrapped_idm_runs_in_nuplan_simulation(logs, experiment, tmp_path) -> None:
    """149 planner steps in nuPlan's simulator, no fallback, and the metric engine scores the run."""
    log = logs[("cut_in", 10000)]
    history, report, planner, metrics = _run_nuplan_simulation(SyntheticScenario(log), experiment, tmp_path)
    assert report.succeeded, report.error_message
    assert len(history.data) == log.num_iterations - 1
    assert len(report.planner_report.compute_trajectory_runtimes) == log.num_iterations - 1
    assert report.planner_report.fallback_reasons == []
    scores = {name: stats[0].metric_score for name, stats in metrics.items() if stats and stats[0].metric_score is not None}
    for name in (
        "no_ego_at_fault_collisions",
        "drivable_area_compliance",
        "driving_direction_compliance",
        "ego_is_making_progress",
        "time_to_collision_within_bound",
        "speed_limit_compliance",
        "ego_progress_along_expert_route",
    ):
        assert name in scores, name
        assert np.isfinite(scores[name])
    # an IDM following its lane on a straight road stays on the road and keeps moving
    assert scores["drivable_area_compliance"] == 1.0
    assert scores["ego_is_making_progress"] == 1.0
    final = history.data[-1].ego_state.rear_axle
    start = log.ego[log.num_history]
    assert np.hypot(final.x - start[0], final.y - start[1]) > 30.0


@pytest.mark.slow
def test_nuplan_and_core_simulators_agree_on_nonreactive_run(logs, tmp_path) -> None:
    """Same scenario, same planner, non-reactive: nuPlan's and the core's ego paths nearly coincide."""
    from betop_planner.sim.engine import simulate

    log = logs[("cut_in", 10000)]
    history, _, _, _ = _run_nuplan_simulation(SyntheticScenario(log), "closed_loop_nonreactive_agents", tmp_path)
    ours = np.array([[s.ego_state.rear_axle.x, s.ego_state.rear_axle.y] for s in history.data])
    core = simulate(log, build_planner("idm")).ego[: len(ours), [EgoIndex.X, EgoIndex.Y]]
    assert np.max(np.linalg.norm(ours - core, axis=1)) < 1.0


# ------------------------------------------------------------------------ scenario + builder
def test_synthetic_scenario_interface(logs) -> None:
    """Iterations, time, past / future sampling and bad iterations of the AbstractScenario."""
    log = logs[("unprotected_left_turn", 10000)]
    scenario = SyntheticScenario(log)
    assert scenario.get_number_of_iterations() == 150
    assert scenario.database_interval == pytest.approx(0.1)
    assert scenario.token == "unprotected_left_turn-10000"
    past = list(scenario.get_ego_past_trajectory(0, 2.0, 20))
    assert len(past) == 20
    np.testing.assert_allclose(ego_state_to_array(past[0]), log.ego[0], atol=1e-9)
    future = list(scenario.get_ego_future_trajectory(10, 1.0, 5))
    assert [f.time_point.time_us for f in future] == [time_point_of_index(log.num_history + 10 + 2 * j).time_us for j in range(1, 6)]
    lights = list(scenario.get_traffic_light_status_at_iteration(0))
    assert {scenario.map_layers.core_id_of[str(t.lane_connector_id)] for t in lights} == set(log.traffic_lights.lane_ids)
    with pytest.raises(ScenarioAdapterError, match="iteration 150"):
        scenario.get_ego_state_at_iteration(150)
    # worker pools pickle scenarios: one made from (type, seed) travels by reference
    import pickle

    again = pickle.loads(pickle.dumps(SyntheticScenario.from_reference("unprotected_left_turn", 10000)))
    assert again.token == scenario.token and again.get_route_roadblock_ids() == scenario.get_route_roadblock_ids()


def test_frame_cache_converts_each_frame_once_and_changes_nothing(logs, monkeypatch) -> None:
    """A planner's history window shifts by one frame per step: with the cache each step converts
    only the new frame, and the tracks equal the uncached conversion."""
    from betop_planner.nuplan import conversions
    from betop_planner.nuplan.conversions import FrameCache, observations_to_tracks

    scenario = SyntheticScenario(logs[("cut_in", 10000)])
    frames = [scenario.get_tracked_objects_at_iteration(k) for k in range(30)]
    calls = []
    convert = conversions._frame_rows
    monkeypatch.setattr(conversions, "_frame_rows", lambda obs, t: calls.append(t) or convert(obs, t))
    cache = FrameCache(capacity=24)
    for start in range(8):
        window = frames[start : start + 21]
        before = len(calls)
        cached = observations_to_tracks(window, cache)
        assert len(calls) - before == (21 if start == 0 else 1)
        plain = observations_to_tracks(window)
        assert list(cached.ids) == list(plain.ids) and cached.states.shape[0] > 1
        for field in ("types", "sizes", "states", "valid"):
            np.testing.assert_array_equal(getattr(cached, field), getattr(plain, field))
    # a new frame object is converted even when an old one had the same position in the window
    fresh = [scenario.get_tracked_objects_at_iteration(k) for k in range(7, 28)]
    before = len(calls)
    observations_to_tracks(fresh, cache)
    assert len(calls) - before == 21


def test_static_objects_and_types_survive_conversion() -> None:
    """Static obstacles become nuPlan StaticObjects and come back as STATIC; boxes keep their size."""
    from nuplan.common.actor_state.static_object import StaticObject

    from betop_planner.common.state import AgentType
    from betop_planner.nuplan.conversions import observations_to_tracks, tracks_to_tracked_objects
    from betop_planner.scene import AgentTracks

    states = np.zeros((3, 2, 5))
    states[:, :, 0] = [[0.0, 1.0], [10.0, 10.0], [5.0, 5.0]]
    states[0, :, 3] = 10.0
    tracks = AgentTracks(
        np.array(["car", "cone", "ped"], dtype=object),
        np.array([int(AgentType.VEHICLE), int(AgentType.STATIC), int(AgentType.PEDESTRIAN)]),
        np.array([[4.5, 2.0], [0.5, 0.5], [0.6, 0.6]]),
        states,
        np.array([[True, True], [True, True], [False, True]]),
    )
    frames = [DetectionsTracks(tracks_to_tracked_objects(tracks, t, time_point_of_index(t))) for t in range(2)]
    assert isinstance(frames[0].tracked_objects.tracked_objects[1], StaticObject)
    back = observations_to_tracks(frames)
    order = [list(back.ids).index(i) for i in tracks.ids]
    np.testing.assert_array_equal(back.types[order], tracks.types)
    np.testing.assert_array_equal(back.valid[order], tracks.valid)
    np.testing.assert_allclose(back.sizes[order], tracks.sizes)
    np.testing.assert_allclose(back.states[order][tracks.valid], tracks.states[tracks.valid])


@pytest.mark.slow
def test_scenario_builder_filters_and_rejects_unknown_tokens() -> None:
    """The builder honours scenario_types / tokens / per-type / limit and names unknown tokens."""
    cfg = _compose(
        [
            "scenario_builder=betop_synthetic",
            "scenario_filter=betop_synthetic_all",
            "scenario_builder.scenarios='cut_in:10000-10002,stop_and_go:10000'",
        ]
    )
    builder = instantiate(cfg.scenario_builder)
    assert isinstance(builder, SyntheticScenarioBuilder)
    from nuplan.planning.script.builders.scenario_filter_builder import build_scenario_filter
    from nuplan.planning.utils.multithreading.worker_sequential import Sequential

    base = build_scenario_filter(cfg.scenario_filter)
    worker = Sequential()

    def tokens(**changes) -> List[str]:
        filt = type(base)(**{**base.__dict__, **changes})
        return [s.token for s in builder.get_scenarios(filt, worker)]

    assert tokens(scenario_types=["stop_and_go"]) == ["stop_and_go-10000"]
    assert tokens(scenario_tokens=["cut_in-10001"]) == ["cut_in-10001"]
    assert tokens(scenario_tokens=[["betop_synthetic_cut_in", "cut_in-10002"]]) == ["cut_in-10002"]
    assert tokens(scenario_types=["cut_in"], limit_total_scenarios=2) == ["cut_in-10000", "cut_in-10001"]
    with pytest.raises(ScenarioSelectionError, match="cut_in-9999"):
        tokens(scenario_tokens=["cut_in-9999"])
    with pytest.raises(ScenarioSelectionError, match="no_such_type"):
        tokens(scenario_types=["no_such_type"])
    scenario = builder.get_scenarios(type(base)(**{**base.__dict__, "scenario_tokens": ["cut_in-10000"]}), worker)[0]
    factory_map = builder.get_map_factory().build_map_from_name(scenario.map_api.map_name)
    assert factory_map.map_name == scenario.map_api.map_name


# ----------------------------------------------------------------------------------- Hydra
@pytest.mark.slow
def test_hydra_configs_compose_through_the_plugin() -> None:
    """planner=betop_core_idm and scenario_builder=betop_synthetic resolve in nuPlan's config tree."""
    cfg = _compose(["+simulation=closed_loop_nonreactive_agents", "planner=betop_core_idm", "scenario_builder=betop_synthetic"])
    planner = instantiate(cfg.planner.betop_core_idm)
    assert isinstance(planner, CorePlannerAdapter) and planner.name() == "betop_core_idm"
    assert planner.observation_type() is DetectionsTracks
    assert cfg.scenario_builder.vehicle_parameters.wheel_base == pytest.approx(3.089)
    betop_cfg = _compose(["planner=betop"]).planner.betop
    if "betop" in available_planners():
        assert isinstance(instantiate(betop_cfg), CorePlannerAdapter)
    else:
        with pytest.raises(Exception, match="unknown planner 'betop'"):
            instantiate(betop_cfg)


def test_plugin_leaves_other_hydra_apps_alone() -> None:
    """The search path grows only for applications that hold nuPlan's configs."""
    from hydra._internal.config_search_path_impl import ConfigSearchPathImpl

    from betop_planner.nuplan.plugin.hydra_plugin import BETOP_NUPLAN_CONFIG_PATH, BetopPlannerSearchPathPlugin

    plugin = BetopPlannerSearchPathPlugin()
    other = ConfigSearchPathImpl()
    other.append("main", "pkg://betop_planner.config")
    plugin.manipulate_search_path(other)
    assert BETOP_NUPLAN_CONFIG_PATH not in [e.path for e in other.get_path()]
    ours = ConfigSearchPathImpl()
    ours.append("main", "file:///x/nuplan/planning/script/config/simulation")
    plugin.manipulate_search_path(ours)
    assert ours.get_path()[-1].path == BETOP_NUPLAN_CONFIG_PATH


@pytest.mark.slow
def test_run_simulation_cli_writes_metrics_and_a_final_score(tmp_path) -> None:
    """The devkit's run_simulation.py, as a subprocess with no PYTHONPATH (the installed plugin finds
    our configs), runs our planner on a synthetic scenario and its aggregator writes a final score
    into an output folder named by the challenge, as docs/nuplan.md says."""
    import nuplan.planning.script.run_simulation as run_simulation
    import pandas as pd

    out = tmp_path / "closed_loop_nonreactive_agents"
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env["NUPLAN_SIMULATION_ALLOW_ANY_BUILDER"] = "1"
    cmd = [
        sys.executable,
        run_simulation.__file__,
        "+simulation=closed_loop_nonreactive_agents",
        "planner=betop_core_idm",
        "scenario_builder=betop_synthetic",
        "scenario_filter=betop_synthetic_all",
        "scenario_builder.scenarios='cut_in:10000'",
        "worker=sequential",
        f"output_dir={out}",
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert list((out / "metrics").glob("*.parquet")), f"no metric files under {out / 'metrics'}"
    assert list(out.glob("*.nuboard")), "no .nuboard file"
    aggregated = list((out / "aggregator_metric").glob("*.parquet"))
    assert aggregated, "the aggregator wrote no final score"
    table = pd.read_parquet(aggregated[0])
    final = table[table["scenario"] == "final_score"]["score"]
    assert len(final) == 1 and 0.0 <= float(final.iloc[0]) <= 1.0


def test_reactive_agent_parameters_match_nuplan_except_bicycles() -> None:
    """The core IDM agents use nuPlan's IDM-agent parameters; the one documented difference in what
    they keep is BICYCLE (nuPlan's CLS-R drops bicycles, ours replay them: docs/crosscheck.md)."""
    from betop_planner.common.state import AgentType
    from betop_planner.sim.idm_agents import IDMAgentsConfig

    theirs = _compose(["+simulation=closed_loop_reactive_agents"]).observation
    ours = IDMAgentsConfig()
    for name in ("target_velocity", "min_gap_to_lead_agent", "headway_time", "accel_max", "decel_max", "minimum_path_length", "radius"):
        assert getattr(ours, name) == pytest.approx(float(theirs[name])), name
    from nuplan.common.actor_state.tracked_objects_types import TrackedObjectType

    from betop_planner.nuplan.conversions import NUPLAN_TO_CORE_TYPE

    their_types = {NUPLAN_TO_CORE_TYPE[TrackedObjectType[t]] for t in theirs.open_loop_detections_types}
    assert set(ours.open_loop_types) - their_types == {int(AgentType.BICYCLE)}
    assert their_types <= set(ours.open_loop_types)
    from betop_planner.sim.idm_agents import NUPLAN_OPEN_LOOP_TYPES

    assert set(NUPLAN_OPEN_LOOP_TYPES) == their_types  # the option that gives nuPlan's rule
