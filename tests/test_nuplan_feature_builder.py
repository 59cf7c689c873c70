"""The devkit feature / target builders over the core feature builder: same arrays from a scenario,
from a simulation PlannerInput and from the core on the converted log; the feature containers
(collate, unpack, serialize, devices); history subsampling; bad inputs.

Every test skips (with the reason) when the nuPlan devkit is not importable.
"""

from __future__ import annotations

import pickle
from typing import Dict

import numpy as np
import pytest

pytest.importorskip("nuplan", reason="nuPlan devkit not installed (see docs/nuplan.md); nuPlan feature-builder tests need it")
pytest.importorskip("geopandas", reason="nuPlan devkit runtime dependencies missing (see docs/nuplan.md)")

import shapely  # noqa: E402
import torch  # noqa: E402
from nuplan.planning.simulation.history.simulation_history_buffer import SimulationHistoryBuffer  # noqa: E402
from nuplan.planning.simulation.planner.abstract_planner import PlannerInitialization, PlannerInput  # noqa: E402
from nuplan.planning.simulation.simulation_time_controller.simulation_iteration import SimulationIteration  # noqa: E402

from betop_planner.features.builder import build_features, build_sample  # noqa: E402
from betop_planner.features.spec import FeatureSpec  # noqa: E402
from betop_planner.nuplan.plugin.feature_builder import (  # noqa: E402
    FEATURE_KEYS,
    TARGET_KEYS,
    BetopFeatureBuilder,
    BetopFeatures,
    BetopTargetBuilder,
    BetopTargets,
    FeatureBuildError,
)
from betop_planner.nuplan.plugin.planner_input import history_window  # noqa: E402
from betop_planner.nuplan.plugin.scenario_log import scenario_to_log  # noqa: E402
from betop_planner.nuplan.world.scenario import SyntheticScenario  # noqa: E402
from betop_planner.scenarios import generate  # noqa: E402

pytestmark = pytest.mark.nuplan

CASES = [("cut_in", 10000), ("signalized_intersection", 10000)]
AGENT_KEYS = ("agent_history", "agent_history_mask", "agent_type", "agent_mask", "ego_pose")


@pytest.fixture(scope="module")
def scenarios() -> Dict[tuple, tuple]:
    """:return: ref -> (original log, SyntheticScenario, converted log)."""
    out = {}
    for ref in CASES:
        log = generate(*ref)
        scenario = SyntheticScenario(log)
        out[ref] = (log, scenario, scenario_to_log(scenario))
    return out


def _planner_input(scenario: SyntheticScenario, iteration: int, buffer_size: int = 21) -> PlannerInput:
    """The PlannerInput nuPlan's simulation hands a planner at an iteration (expert past)."""
    past = buffer_size - 1
    buffer = SimulationHistoryBuffer.initialize_from_list(
        buffer_size=buffer_size,
        ego_states=list(scenario.get_ego_past_trajectory(iteration, past * 0.1, past)) + [scenario.get_ego_state_at_iteration(iteration)],
        observations=list(scenario.get_past_tracked_objects(iteration, past * 0.1, past)) + [scenario.get_tracked_objects_at_iteration(iteration)],
        sample_interval=scenario.database_interval,
    )
    return PlannerInput(
        iteration=SimulationIteration(scenario.get_time_point(iteration), iteration),
        history=buffer,
        traffic_light_data=list(scenario.get_traffic_light_status_at_iteration(iteration)),
    )


def _initialization(scenario: SyntheticScenario) -> PlannerInitialization:
    return PlannerInitialization(scenario.get_route_roadblock_ids(), scenario.get_mission_goal(), scenario.map_api)


def _assert_same(a: Dict[str, np.ndarray], b: Dict[str, np.ndarray], keys) -> None:
    for k in keys:
        assert a[k].dtype == b[k].dtype, k
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


@pytest.mark.parametrize("ref", CASES)
def test_scenario_simulation_and_core_features_agree(scenarios, ref) -> None:
    """From the scenario, from a simulation input at iteration 0 and the core on the converted log: equal arrays."""
    _, scenario, ours = scenarios[ref]
    builder = BetopFeatureBuilder()
    from_scenario = builder.get_features_from_scenario(scenario).numpy()
    from_simulation = BetopFeatureBuilder().get_features_from_simulation(_planner_input(scenario, 0), _initialization(scenario)).numpy()
    core = build_features(ours.scene_at(0))
    assert set(from_scenario) == set(FEATURE_KEYS)
    _assert_same(from_scenario, from_simulation, FEATURE_KEYS)
    _assert_same(from_scenario, core, FEATURE_KEYS)
    assert from_scenario["agent_mask"].sum() > 1 and from_scenario["map_mask"].sum() > 10


def test_simulation_features_later_iteration_and_longer_buffer(scenarios) -> None:
    """A longer history buffer is cut to the spec's history; a later iteration matches the log's scene there."""
    _, scenario, ours = scenarios[("cut_in", 10000)]
    features = BetopFeatureBuilder().get_features_from_simulation(_planner_input(scenario, 60, buffer_size=31), _initialization(scenario))
    _assert_same(features.numpy(), build_features(ours.scene_at(60)), FEATURE_KEYS)


@pytest.mark.parametrize("ref", CASES)
def test_targets_equal_the_core_sample(scenarios, ref) -> None:
    """Targets and BeTop labels of iteration 0 equal the core build_sample on the converted log."""
    _, scenario, ours = scenarios[ref]
    targets = BetopTargetBuilder().get_targets(scenario).numpy()
    assert set(targets) == set(TARGET_KEYS)
    _assert_same(targets, build_sample(ours, 0), TARGET_KEYS)
    assert targets["agent_future_mask"][0].all()  # ego's expert future is logged for all 8 s


def test_agents_and_map_geometry_match_the_original_log(scenarios) -> None:
    """Against the core on the *original* synthetic log: agent arrays equal; map polylines trace the same roads.

    The map differs only in how it is cut (nuPlan's schema splits directly linked lanes with bridge
    connectors and renames every object), so points are compared as geometry.
    """
    log, scenario, _ = scenarios[("cut_in", 10000)]
    spec = FeatureSpec(num_polylines=512, map_radius=40.0)
    ours = BetopFeatureBuilder(spec=spec).get_features_from_scenario(scenario).numpy()
    core = build_features(log.scene_at(0), spec)
    for k in AGENT_KEYS:
        np.testing.assert_allclose(ours[k], core[k], atol=1e-5, err_msg=k)

    def points(f, inner: float) -> np.ndarray:
        xy = f["map_points"][..., :2][f["map_points_mask"] & f["map_mask"][:, None]]
        return xy[np.linalg.norm(xy, axis=-1) < inner]

    def lines(f):
        return shapely.MultiLineString([pts[:, :2] for pts, m in zip(f["map_points"], f["map_mask"]) if m])

    inner = spec.map_radius - spec.polyline_length  # pieces straddling the radius are cut differently
    for a, b in ((ours, core), (core, ours)):
        d = shapely.distance(lines(b), shapely.points(points(a, inner)))
        assert d.max() < 0.02


def test_feature_containers_collate_unpack_and_move() -> None:
    """collate -> batched tensors; unpack gives the samples back; serialize round-trips; missing keys raise."""
    rng = np.random.default_rng(0)
    samples = []
    for _ in range(3):
        data = {k: rng.normal(size=(4, 2)).astype(np.float32) for k in FEATURE_KEYS}
        data["agent_mask"] = rng.uniform(size=4) > 0.5  # [A] names the unbatched rank
        samples.append(BetopFeatures(data))
    batch = BetopFeatures.collate([s.to_feature_tensor() for s in samples])
    assert batch.is_batched and not samples[0].is_batched
    assert isinstance(batch.data["agent_history"], torch.Tensor) and batch.data["agent_history"].shape == (3, 4, 2)
    assert batch.data["agent_mask"].dtype == torch.bool
    for got, want in zip(batch.unpack(), samples):
        for k in FEATURE_KEYS:
            np.testing.assert_array_equal(got.numpy()[k], want.data[k])
    moved = samples[0].to_device(torch.device("cpu"))
    assert all(isinstance(v, torch.Tensor) for v in moved.data.values())
    again = BetopFeatures.deserialize(samples[1].serialize())
    np.testing.assert_array_equal(again.data["map_points"], samples[1].data["map_points"])
    assert samples[0].unpack() == [samples[0]]
    with pytest.raises(FeatureBuildError, match="agent_future"):
        BetopTargets({k: np.zeros(2) for k in TARGET_KEYS if k != "agent_future"})
    assert BetopFeatureBuilder.get_feature_type() is BetopFeatures and BetopTargetBuilder.get_feature_type() is BetopTargets
    assert BetopFeatureBuilder.get_feature_unique_name() != BetopTargetBuilder.get_feature_unique_name()


def test_history_window_subsamples_to_the_core_step() -> None:
    """A 20 Hz buffer gives every second entry ending at the present; a 10 Hz one the last entries."""
    items = list(range(41))
    assert history_window(items, 0.05, 21) == list(range(0, 41, 2))
    assert history_window(items, 0.1, 5) == [36, 37, 38, 39, 40]
    assert history_window(items, None, 3) == [38, 39, 40]
    assert history_window(items[:3], 0.1, 21) == [0, 1, 2]
    with pytest.raises(ValueError, match="0.07"):
        history_window(items, 0.07, 21)


def test_builder_pickles_without_its_map_cache(scenarios) -> None:
    """Worker pools pickle builders: the region cache stays behind and features are unchanged."""
    _, scenario, _ = scenarios[("cut_in", 10000)]
    builder = BetopFeatureBuilder()
    before = builder.get_features_from_scenario(scenario).numpy()
    assert builder.map_cache.num_builds == 1
    clone = pickle.loads(pickle.dumps(builder))
    assert clone._cache is None
    _assert_same(clone.get_features_from_scenario(scenario).numpy(), before, FEATURE_KEYS)
    with pytest.raises(FeatureBuildError, match="map_radius"):
        BetopFeatureBuilder(map_radius=50.0)
    assert BetopFeatureBuilder(spec={"num_polylines": 8}).spec.num_polylines == 8


def test_devkit_feature_cache_round_trip(scenarios, tmp_path) -> None:
    """The devkit's pickle feature cache stores and restores the features unchanged."""
    pytest.importorskip("joblib", reason="the devkit's feature cache module imports joblib, absent from this venv")
    from nuplan.planning.training.preprocessing.utils.feature_cache import FeatureCachePickle

    _, scenario, _ = scenarios[("cut_in", 10000)]
    features = BetopFeatureBuilder().get_features_from_scenario(scenario)
    store = FeatureCachePickle()
    assert store.store_computed_feature_to_folder(tmp_path / "betop_features", features)
    loaded = store.load_computed_feature_from_folder(tmp_path / "betop_features", BetopFeatures)
    assert isinstance(loaded, BetopFeatures)
    _assert_same(loaded.numpy(), features.numpy(), FEATURE_KEYS)
