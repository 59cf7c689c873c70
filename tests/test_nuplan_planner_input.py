"""The one PlannerInput -> Scene conversion: each parameter does what its docstring says, and the
planner adapter and the feature builder are that conversion with their own parameters.

Every test skips (with the reason) when the nuPlan devkit is not importable.
"""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("nuplan", reason="nuPlan devkit not installed (see docs/nuplan.md); planner-input tests need it")
pytest.importorskip("geopandas", reason="nuPlan devkit runtime dependencies missing (see docs/nuplan.md)")

from nuplan.planning.simulation.history.simulation_history_buffer import SimulationHistoryBuffer  # noqa: E402
from nuplan.planning.simulation.planner.abstract_planner import PlannerInitialization, PlannerInput  # noqa: E402
from nuplan.planning.simulation.simulation_time_controller.simulation_iteration import SimulationIteration  # noqa: E402

from betop_planner.common.state import DT  # noqa: E402
from betop_planner.nuplan.conversions import ConversionError  # noqa: E402
from betop_planner.nuplan.plugin.feature_builder import FeatureBuildError, scene_from_simulation  # noqa: E402
from betop_planner.nuplan.plugin.map_api import RoadMapCache  # noqa: E402
from betop_planner.nuplan.plugin.planner_input import region_around_present, route_in_region, scene_from_planner_input  # noqa: E402
from betop_planner.nuplan.plugin.planners import CorePlannerAdapter  # noqa: E402
from betop_planner.nuplan.world.scenario import SyntheticScenario  # noqa: E402
from betop_planner.scenarios import generate  # noqa: E402
from betop_planner.scene import Scene  # noqa: E402

pytestmark = pytest.mark.nuplan

ITERATION = 40


@pytest.fixture(scope="module")
def scenario() -> SyntheticScenario:
    """:return: a synthetic scenario behind nuPlan's scenario API."""
    return SyntheticScenario(generate("cut_in", 10000))


def _initialization(scenario: SyntheticScenario) -> PlannerInitialization:
    return PlannerInitialization(scenario.get_route_roadblock_ids(), scenario.get_mission_goal(), scenario.map_api)


def _planner_input(scenario: SyntheticScenario, buffer_size: int, sample_interval: float = DT, drop_observation: bool = False) -> PlannerInput:
    """:return: the expert's past as nuPlan's buffer holds it at :data:`ITERATION`, entries labelled
    ``sample_interval`` apart; ``drop_observation`` leaves one observation out."""
    past = buffer_size - 1
    egos = list(scenario.get_ego_past_trajectory(ITERATION, past * DT, past)) + [scenario.get_ego_state_at_iteration(ITERATION)]
    observations = list(scenario.get_past_tracked_objects(ITERATION, past * DT, past)) + [scenario.get_tracked_objects_at_iteration(ITERATION)]
    buffer = SimulationHistoryBuffer.initialize_from_list(
        buffer_size=buffer_size,
        ego_states=egos,
        observations=observations,
        sample_interval=sample_interval,
    )
    if drop_observation:  # the buffer refuses unequal lists, so shorten it after the check
        buffer._observations_buffer.popleft()
    return PlannerInput(
        iteration=SimulationIteration(scenario.get_time_point(ITERATION), ITERATION),
        history=buffer,
        traffic_light_data=list(scenario.get_traffic_light_status_at_iteration(ITERATION)),
    )


def _assert_same_scene(a: Scene, b: Scene) -> None:
    assert (a.scenario_id, a.iteration, a.time_s, a.route_roadblock_ids) == (b.scenario_id, b.iteration, b.time_s, b.route_roadblock_ids)
    assert a.map is b.map and a.traffic_lights == b.traffic_lights
    np.testing.assert_array_equal(a.ego_history, b.ego_history)
    np.testing.assert_array_equal(a.mission_goal, b.mission_goal)
    np.testing.assert_array_equal(a.agents.states, b.agents.states)
    np.testing.assert_array_equal(a.agents.valid, b.agents.valid)
    assert list(a.agents.ids) == list(b.agents.ids)


def test_history_window_and_time_base(scenario) -> None:
    """None keeps the whole buffer on the iteration clock; n keeps n + 1 entries at 0.1 s and the
    sample-interval clock reads the buffer's spacing."""
    init = _initialization(scenario)
    cache = RoadMapCache()
    whole = scene_from_planner_input(_planner_input(scenario, 22), init, "x", map_cache=cache)
    assert len(whole.ego_history) == 22 and whole.agents.valid.shape[1] == 22
    assert whole.time_s == ITERATION * DT
    half_step = _planner_input(scenario, 41, sample_interval=0.05)  # 0.05 s labels: every 2nd entry is 0.1 s apart
    windowed = scene_from_planner_input(half_step, init, "x", num_history=5, time_base="sample_interval", map_cache=cache)
    np.testing.assert_array_equal(windowed.ego_history, whole.ego_history[-11::2])
    assert windowed.time_s == ITERATION * 0.05
    with pytest.raises(ValueError, match="time_base"):
        scene_from_planner_input(half_step, init, "x", time_base="wall_clock", map_cache=cache)  # type: ignore[arg-type]


def test_map_region_route_and_errors(scenario) -> None:
    """A held region is used as given, a cache is asked around ego; the route is cut to the region
    only when asked; a length mismatch raises the named error type."""
    init = _initialization(scenario)
    current = _planner_input(scenario, 21)
    cache = RoadMapCache()
    region = region_around_present(cache, init.map_api, current.history.ego_states, init.route_roadblock_ids)
    held = scene_from_planner_input(current, init, "x", region=region, filter_route=True)
    asked = scene_from_planner_input(current, init, "x", map_cache=cache)
    assert held.map is asked.map is region.road_map
    assert held.route_roadblock_ids == route_in_region(init.route_roadblock_ids, region)
    assert set(held.route_roadblock_ids) <= set(region.road_map.roadblocks)
    assert asked.route_roadblock_ids == tuple(init.route_roadblock_ids)
    with pytest.raises(ValueError, match="exactly one"):
        scene_from_planner_input(current, init, "x")
    with pytest.raises(ValueError, match="exactly one"):
        scene_from_planner_input(current, init, "x", region=region, map_cache=cache)
    broken = _planner_input(scenario, 21, drop_observation=True)
    with pytest.raises(ConversionError, match="21 ego states but 20 observations"):
        scene_from_planner_input(broken, init, "x", map_cache=cache)
    with pytest.raises(FeatureBuildError, match="21 ego states but 20 observations"):
        scene_from_planner_input(broken, init, "x", map_cache=cache, history_error=FeatureBuildError)


def test_both_callers_are_the_one_conversion(scenario) -> None:
    """The adapter's and the feature builder's scenes are the conversion with their parameters."""
    init = _initialization(scenario)
    current = _planner_input(scenario, 22)
    adapter = CorePlannerAdapter("idm")
    adapter.initialize(init)
    ours = adapter._scene(current)
    region = adapter.map_cache.region(init.map_api, current.history.ego_states[-1].rear_axle.array, tuple(init.route_roadblock_ids))
    _assert_same_scene(ours, scene_from_planner_input(current, init, adapter.name(), region=region, filter_route=True))
    cache = RoadMapCache()
    built = scene_from_simulation(current, init, cache, 20)
    _assert_same_scene(
        built,
        scene_from_planner_input(
            current,
            init,
            "simulation",
            num_history=20,
            time_base="sample_interval",
            map_cache=cache,
        ),
    )
    assert len(ours.ego_history) == 22 and len(built.ego_history) == 21
