"""nuPlan AbstractScenario -> core ScenarioLog: round trip through SyntheticScenario, iteration
strides, and the errors for broken maps, routes and short histories.

Every test skips (with the reason) when the nuPlan devkit is not importable.
"""

from __future__ import annotations

from typing import Dict, List

import numpy as np
import pytest

pytest.importorskip("nuplan", reason="nuPlan devkit not installed (see docs/nuplan.md); nuPlan scenario-log tests need it")
pytest.importorskip("geopandas", reason="nuPlan devkit runtime dependencies missing (see docs/nuplan.md)")

import shapely  # noqa: E402

from betop_planner.nuplan.plugin.scenario_log import (  # noqa: E402
    MissingMapLayerError,
    ScenarioLogConfig,
    ScenarioLogConversionError,
    UnknownRouteRoadblockError,
    iteration_stride,
    map_region_of_path,
    scenario_to_log,
)
from betop_planner.nuplan.world.maps_db import BRIDGE_SUFFIX, InMemoryMapsDB, MapsDBError  # noqa: E402
from betop_planner.nuplan.world.scenario import SyntheticScenario  # noqa: E402
from betop_planner.scenarios import generate  # noqa: E402
from betop_planner.scene import ScenarioLog  # noqa: E402

pytestmark = pytest.mark.nuplan

CASES = [("cut_in", 10000), ("signalized_intersection", 10000)]
WHOLE_MAP = ScenarioLogConfig(map_margin=2000.0)  # region holding every lane of a synthetic map


@pytest.fixture(scope="module")
def converted() -> Dict[tuple, tuple]:
    """:return: ref -> (original log, SyntheticScenario, converted log over the whole map)."""
    out = {}
    for ref in CASES:
        log = generate(*ref)
        scenario = SyntheticScenario(log)
        out[ref] = (log, scenario, scenario_to_log(scenario, WHOLE_MAP))
    return out


def _assert_tracks_equal(ours: ScenarioLog, core: ScenarioLog, rows: slice = slice(None)) -> None:
    """Tracks match by track token; agents never observed in the log do not exist for nuPlan."""
    seen = core.agents.valid[:, rows].any(axis=1)
    ref = core.agents.select(seen)
    index = {tok: n for n, tok in enumerate(ours.agents.ids)}
    assert set(index) == set(ref.ids)
    idx = np.array([index[t] for t in ref.ids])
    valid = ref.valid[:, rows]
    np.testing.assert_array_equal(ours.agents.valid[idx], valid)
    np.testing.assert_array_equal(ours.agents.types[idx], ref.types)
    np.testing.assert_allclose(ours.agents.sizes[idx], ref.sizes)
    np.testing.assert_allclose(ours.agents.states[idx][valid], ref.states[:, rows][valid], atol=1e-9)


@pytest.mark.parametrize("ref", CASES)
def test_round_trip_keeps_ego_tracks_lights_route(converted, ref) -> None:
    """SyntheticScenario(log) -> scenario_to_log equals the log, ids translated through the maps DB tables."""
    log, scenario, ours = converted[ref]
    layers = scenario.map_layers
    assert ours.scenario_id == scenario.token == f"{ref[0]}-{ref[1]}"
    assert ours.scenario_type == log.scenario_type
    assert (ours.num_history, ours.num_iterations, ours.num_steps) == (log.num_history, log.num_iterations, log.num_steps)
    np.testing.assert_allclose(ours.ego, log.ego, atol=1e-9)
    np.testing.assert_allclose(ours.mission_goal, log.mission_goal)
    _assert_tracks_equal(ours, log)
    assert layers.core_route(list(ours.route_roadblock_ids)) == list(log.route_roadblock_ids)
    for k in range(log.num_steps):
        lights = {layers.core_id_of[lid]: s for lid, s in ours.traffic_lights.at(k).items()}
        assert lights == log.traffic_lights.at(k), k
    # the same scene at an iteration: the log's own indexing agrees
    np.testing.assert_allclose(ours.scene_at(37).ego_history, log.scene_at(37).ego_history, atol=1e-9)
    assert ours.metadata["token"] == scenario.token and ours.metadata["iteration_stride"] == 1


@pytest.mark.parametrize("ref", CASES)
def test_round_trip_keeps_lane_geometry(converted, ref) -> None:
    """Every core lane comes back (a bridged lane as its head plus bridge tails) with its geometry and attributes."""
    log, scenario, ours = converted[ref]
    layers = scenario.map_layers
    back: Dict[str, List[str]] = {}  # core lane id -> converted lane ids covering it
    for lid in ours.map.lanes:
        core_id = layers.core_id_of[lid]
        owner = core_id.split(BRIDGE_SUFFIX)[0]
        assert owner in log.map.lanes, core_id
        back.setdefault(owner, []).append(lid)
    assert set(back) == set(log.map.lanes)
    for core_id, lane in log.map.lanes.items():
        pieces = [ours.map.lanes[lid] for lid in back[core_id]]
        merged = shapely.union_all([shapely.LineString(p.centerline) for p in pieces])
        assert shapely.hausdorff_distance(merged, shapely.LineString(lane.centerline)) < 1e-6, core_id
        head = ours.map.lanes[layers.fid(core_id)]
        assert head.is_connector == lane.is_connector
        assert head.speed_limit == pytest.approx(lane.speed_limit)
        assert head.has_traffic_light == lane.has_traffic_light
        assert layers.core_id_of[head.roadblock_id].split("@")[0] == lane.roadblock_id
    assert ours.map.name == scenario.map_api.map_name


def test_default_region_covers_the_ego_path_with_margin(converted) -> None:
    """The default region holds every lane within the margin of any ego position."""
    log, scenario, _ = converted[("cut_in", 10000)]
    ours = scenario_to_log(scenario)
    centre, radius = map_region_of_path(log.ego[:, :2], ScenarioLogConfig().map_margin)
    assert np.linalg.norm(log.ego[:, :2] - centre, axis=1).max() <= radius - ScenarioLogConfig().map_margin + 1e-9
    near = {ln.id for k in (0, 120, log.num_steps - 1) for ln in log.map.lanes_in_radius(log.ego[k, :2], 50.0)}
    have = {scenario.map_layers.core_id_of[lid].split(BRIDGE_SUFFIX)[0] for lid in ours.map.lanes}
    assert near <= have


class _HalfIntervalScenario(SyntheticScenario):
    """Claims 0.05 s between iterations (as nuPlan's 20 Hz logs), so every second iteration is kept."""

    @property
    def database_interval(self) -> float:
        return 0.05


def test_faster_scenarios_keep_every_stride_th_iteration() -> None:
    """A 0.05 s scenario keeps iterations 0, 2, 4, ...; history and future come at 0.1 s."""
    log = generate("cut_in", 10000)
    ours = scenario_to_log(_HalfIntervalScenario(log), ScenarioLogConfig(max_iterations=30))
    h = log.num_history
    assert ours.num_iterations == 30 and ours.metadata["iteration_stride"] == 2
    np.testing.assert_allclose(ours.ego[:h], log.ego[:h], atol=1e-9)
    np.testing.assert_allclose(ours.ego[h : h + 30], log.ego[h : h + 60 : 2], atol=1e-9)
    last = h + 58  # log index of the last kept iteration
    np.testing.assert_allclose(ours.ego[h + 30 :], log.ego[last + 1 : last + 81], atol=1e-9)
    assert iteration_stride(0.1) == 1 and iteration_stride(0.025) == 4
    with pytest.raises(ScenarioLogConversionError, match="'tok'.*0.03"):
        iteration_stride(0.03, "tok")


class _HidingMapsDB(InMemoryMapsDB):
    """A maps DB that lost one vector layer, as a GPKG without it would."""

    def __init__(self, hidden: str) -> None:
        super().__init__()
        self._hidden = hidden

    def load_vector_layer(self, location: str, layer_name: str):  # type: ignore[no-untyped-def]
        if layer_name == self._hidden:
            raise MapsDBError(f"map '{location}' has no vector layer '{layer_name}'")
        return super().load_vector_layer(location, layer_name)


class _BadRouteScenario(SyntheticScenario):
    """Appends a roadblock id the map does not hold to the route."""

    def get_route_roadblock_ids(self) -> List[str]:
        return super().get_route_roadblock_ids() + ["999999"]


class _ShortHistoryScenario(SyntheticScenario):
    """Returns only half the requested ego past, as a scenario at the start of a log would."""

    def get_ego_past_trajectory(self, iteration, time_horizon, num_samples=None):  # type: ignore[no-untyped-def]
        return list(super().get_ego_past_trajectory(iteration, time_horizon, num_samples))[10:]


def test_broken_maps_routes_and_histories_raise_named_errors() -> None:
    """Missing layer, unknown route roadblock, short history: ValueErrors naming token and culprit."""
    log = generate("cut_in", 10000)
    with pytest.raises(MissingMapLayerError, match=r"cut_in-10000.*LANE_CONNECTOR.*lane_connectors"):
        scenario_to_log(SyntheticScenario(log, maps_db=_HidingMapsDB("lane_connectors")))
    with pytest.raises(UnknownRouteRoadblockError, match=r"cut_in-10000.*'999999'"):
        scenario_to_log(_BadRouteScenario(log))
    with pytest.raises(ScenarioLogConversionError, match=r"cut_in-10000.*'ego states': 10"):
        scenario_to_log(_ShortHistoryScenario(log))
    assert issubclass(MissingMapLayerError, ValueError) and issubclass(UnknownRouteRoadblockError, ValueError)
    with pytest.raises(ValueError, match="map_margin"):
        ScenarioLogConfig(map_margin=0.0)
