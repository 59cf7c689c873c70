"""nuBoard opens a run of the devkit's ``run_simulation.py`` on a synthetic scenario.

nuBoard is a bokeh server; these tests do what it does when a page loads, without a server or a
browser: ``run_nuboard.initialize_nuboard`` on nuBoard's own Hydra config (with
``scenario_builder=betop_synthetic``), ``NuBoard.main_page`` on a bare ``Document``, and the
overview / histogram / scenario tabs built from the ``.nuboard`` file the simulation wrote. Bokeh
runs "next tick" callbacks only inside a server session, so the tests run them by hand.

Every test skips (with the reason) when the nuPlan devkit or bokeh is not importable.
"""

from __future__ import annotations

import importlib
import os
import subprocess
import sys
import types
from pathlib import Path
from typing import Dict, Iterator, List

import numpy as np
import pytest

pytest.importorskip("nuplan", reason="nuPlan devkit not installed (see docs/nuplan.md); nuBoard tests need it")
pytest.importorskip("geopandas", reason="nuPlan devkit runtime dependencies missing (see docs/nuplan.md)")
pytest.importorskip("bokeh", reason="nuBoard needs bokeh==2.4.3 (see docs/nuboard.md)")

import pandas as pd  # noqa: E402
import shapely  # noqa: E402
from bokeh.document.document import Document  # noqa: E402
from bokeh.models import DataTable  # noqa: E402
from bokeh.server.callbacks import NextTickCallback  # noqa: E402
from hydra import compose, initialize_config_module  # noqa: E402
from hydra.core.global_hydra import GlobalHydra  # noqa: E402
from omegaconf import DictConfig  # noqa: E402

from betop_planner.nuplan.world.maps_db import MapsDBError  # noqa: E402
from betop_planner.nuplan.world.scenario import SyntheticScenario  # noqa: E402

pytestmark = [pytest.mark.nuplan, pytest.mark.slow]

REPO_ROOT = Path(__file__).resolve().parents[1]
# The metric aggregator reads only metric files whose path names its challenge; nuPlan's default
# output_dir (exp_root/simulation/<challenge>/<date>) always does, so the test's must too.
CHALLENGE = "closed_loop_nonreactive_agents"
PLANNER = "betop_core_idm"
SCENARIO_TYPE, SEED = "cut_in", 10000
TOKEN = "cut_in-10000"
LOG_NAME = "betop_synthetic_cut_in"
HISTOGRAM_METRICS = ["drivable_area_compliance", "ego_progress_along_expert_route"]
# Modules nuBoard imports for features a test does not touch: nest_asyncio (nested event loops in
# Jupyter, applied when run_nuboard is imported) and selenium (the "Render video" button).
OPTIONAL_NUBOARD_MODULES = ("nest_asyncio", "selenium")


# ------------------------------------------------------------------------------------ helpers
def _ensure_plugin_importable() -> None:
    """The search-path plugin is found by Hydra once ``hydra_plugins`` is on sys.path (installed or repo root)."""
    try:
        importlib.import_module("hydra_plugins.betop_planner_searchpath.betop_planner_searchpath")
    except ImportError:
        sys.path.insert(0, str(REPO_ROOT))


def _stub_missing_optional_modules(monkeypatch: pytest.MonkeyPatch) -> List[str]:
    """Stand in for nuBoard's optional imports where they are not installed.

    :param monkeypatch: where the stand-ins are registered (undone when it closes).
    :return: names of the modules stubbed.
    """
    stubbed = []
    for name in OPTIONAL_NUBOARD_MODULES:
        try:
            importlib.import_module(name)
        except ImportError:
            module = types.ModuleType(name)
            if name == "nest_asyncio":
                module.apply = lambda *args, **kwargs: None  # type: ignore[attr-defined]
            else:
                webdriver = types.ModuleType(f"{name}.webdriver")
                module.webdriver = webdriver  # type: ignore[attr-defined]
                monkeypatch.setitem(sys.modules, webdriver.__name__, webdriver)
            monkeypatch.setitem(sys.modules, name, module)
            stubbed.append(name)
    return stubbed


def _compose_nuboard(simulation_dir: Path) -> DictConfig:
    """:param simulation_dir: run_simulation's output_dir. :return: nuBoard's config as run_nuboard.py composes it."""
    _ensure_plugin_importable()
    GlobalHydra.instance().clear()
    initialize_config_module("nuplan.planning.script.config.nuboard", version_base=None)
    try:
        return compose(
            "default_nuboard",
            overrides=[
                "scenario_builder=betop_synthetic",
                f"scenario_builder.scenarios='{SCENARIO_TYPE}:{SEED}'",
                f"simulation_path=[{simulation_dir}]",
                "async_scenario_rendering=false",  # render in this thread: no race with the assertions
            ],
        )
    finally:
        GlobalHydra.instance().clear()


def _run_next_tick_callbacks(doc: Document, max_rounds: int = 10) -> int:
    """Run the "next tick" callbacks a bokeh server would run, until none is left.

    :param doc: the document the tabs draw into.
    :param max_rounds: callbacks may add callbacks; give up after this many rounds.
    :return: how many callbacks ran.
    """
    ran = 0
    for _ in range(max_rounds):
        pending = [cb for cb in doc.session_callbacks if isinstance(cb, NextTickCallback)]
        if not pending:
            return ran
        for cb in pending:
            doc.remove_next_tick_callback(cb)
            cb.callback()
            ran += 1
    raise AssertionError(f"next-tick callbacks still pending after {max_rounds} rounds")


def _polygons(xs: List, ys: List) -> List[shapely.Polygon]:
    """:param xs: bokeh multi_polygons xs (per polygon: [[ring]]). :param ys: same for y. :return: shapely polygons."""
    return [shapely.Polygon(np.column_stack([x[0][0], y[0][0]])) for x, y in zip(xs, ys)]


# ----------------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def simulation_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """:return: output_dir of the devkit's run_simulation.py (IDM, one synthetic scenario, CLS-NR)."""
    import nuplan.planning.script.run_simulation as run_simulation

    out = tmp_path_factory.mktemp("nuboard") / CHALLENGE
    env = dict(
        os.environ,
        NUPLAN_SIMULATION_ALLOW_ANY_BUILDER="1",
        OMP_NUM_THREADS="1",
        PYTHONPATH=os.pathsep.join([str(REPO_ROOT), os.environ.get("PYTHONPATH", "")]),
    )
    cmd = [
        sys.executable,
        run_simulation.__file__,
        f"+simulation={CHALLENGE}",
        f"planner={PLANNER}",
        "scenario_builder=betop_synthetic",
        "scenario_filter=betop_synthetic_all",
        f"scenario_builder.scenarios='{SCENARIO_TYPE}:{SEED}'",
        "worker=sequential",
        f"output_dir={out}",
        # the PDF summary is not read by nuBoard and costs ~10 s
        "main_callback=[time_callback,metric_file_callback,metric_aggregator_callback]",
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out


@pytest.fixture(scope="module")
def nuboard_env() -> Iterator[List[str]]:
    """:return: names of the optional nuBoard modules stubbed for this module's tests."""
    with pytest.MonkeyPatch.context() as monkeypatch:
        yield _stub_missing_optional_modules(monkeypatch)


@pytest.fixture(scope="module")
def nuboard_cfg(simulation_dir: Path, nuboard_env: List[str]) -> DictConfig:
    """:return: nuBoard's config after run_nuboard's own updates."""
    from nuplan.planning.script.builders.utils.utils_config import update_config_for_nuboard

    cfg = _compose_nuboard(simulation_dir)
    update_config_for_nuboard(cfg)
    return cfg


@pytest.fixture(scope="module")
def experiment_file_data(nuboard_cfg: DictConfig):  # type: ignore[no-untyped-def]
    """:return: ExperimentFileData read from the .nuboard file(s) under simulation_path, as NuBoard.main_page reads it."""
    from nuplan.planning.nuboard.base.experiment_file_data import ExperimentFileData
    from nuplan.planning.nuboard.utils.utils import check_nuboard_file_paths, read_nuboard_file_paths

    paths = check_nuboard_file_paths(list(nuboard_cfg.simulation_path))
    assert len(paths) == 1 and paths[0].suffix == ".nuboard", paths
    return ExperimentFileData(file_paths=read_nuboard_file_paths(paths))


@pytest.fixture(scope="module")
def aggregator_scores(simulation_dir: Path) -> pd.DataFrame:
    """:return: the weighted-average aggregator's table, read straight from its parquet file."""
    files = list((simulation_dir / "aggregator_metric").glob(f"{CHALLENGE}_weighted_average*.parquet"))
    assert len(files) == 1, files
    return pd.read_parquet(files[0])


# -------------------------------------------------------------------------------------- tests
def test_nuboard_main_page_builds_and_shows_the_planner_score(nuboard_cfg, aggregator_scores) -> None:
    """run_nuboard's initialize_nuboard + NuBoard.main_page: the overview table holds our final score."""
    from nuplan.planning.script.run_nuboard import initialize_nuboard

    board = initialize_nuboard(nuboard_cfg)
    doc = Document()
    board.main_page(doc)
    tables = [t for t in doc.select({"type": DataTable}) if PLANNER in t.source.data]
    assert len(tables) == 1, "overview table with the planner's column not found"
    data = tables[0].source.data
    final = aggregator_scores.loc[aggregator_scores["scenario"] == "final_score", "score"].item()
    assert data["scenario_type"][0] == "all (1)"
    assert data[PLANNER][0] == pytest.approx(final, abs=1e-4)  # nuBoard rounds to 4 decimals
    assert f"{SCENARIO_TYPE} (1)" in data["scenario_type"]


def test_overview_tab_lists_planner_and_scenario_type_scores(experiment_file_data, aggregator_scores) -> None:
    """The overview tab's table: one row for all scenarios, one per scenario type, our planner's column."""
    from nuplan.planning.nuboard.tabs.overview_tab import OverviewTab

    tab = OverviewTab(doc=Document(), experiment_file_data=experiment_file_data)
    tab.file_paths_on_change(experiment_file_data=experiment_file_data, experiment_file_active_index=[0])
    assert tab.planner_checkbox_group.labels == [PLANNER]
    data = tab.table.source.data
    by_type = dict(zip(data["scenario_type"], data[PLANNER]))
    expected = aggregator_scores.set_index("scenario")["score"]
    assert by_type["all (1)"] == pytest.approx(expected["final_score"], abs=1e-4)
    assert by_type[f"{SCENARIO_TYPE} (1)"] == pytest.approx(expected[SCENARIO_TYPE], abs=1e-4)
    assert 0.0 <= by_type["all (1)"] <= 1.0


def test_histogram_tab_shows_metric_values_of_the_run(experiment_file_data, simulation_dir) -> None:
    """Histograms of chosen metrics carry the statistics stored in the metric parquet files."""
    from nuplan.planning.nuboard.tabs.histogram_tab import HistogramTab

    tab = HistogramTab(doc=Document(), experiment_file_data=experiment_file_data)
    tab.file_paths_on_change(experiment_file_data=experiment_file_data, experiment_file_active_index=[0])
    assert tab.scenario_type_multi_choice.options == ["all", SCENARIO_TYPE]
    assert set(HISTOGRAM_METRICS) <= set(tab.metric_name_multi_choice.options)
    tab.scenario_type_multi_choice.value = [SCENARIO_TYPE]
    tab.metric_name_multi_choice.value = HISTOGRAM_METRICS
    tab._setting_modal_query_button_on_click()  # the "Search" button of the histogram modal
    aggregated = tab._aggregated_data
    assert aggregated is not None and set(HISTOGRAM_METRICS) <= set(aggregated)
    for metric in HISTOGRAM_METRICS:
        row = pd.read_parquet(simulation_dir / "metrics" / f"{metric}.parquet").iloc[0]
        (histogram,) = aggregated[metric]
        assert histogram.planner_name == PLANNER
        for stat_name, stat in histogram.statistics.items():
            assert stat.scenarios == [f"{TOKEN} ({LOG_NAME})"]
            np.testing.assert_allclose(stat.values, [float(row[f"{stat_name}_stat_value"])])
    assert len(tab.histogram_plots.children) == 1


def test_scenario_tab_renders_the_synthetic_map_and_ego(nuboard_cfg, experiment_file_data, aggregator_scores) -> None:
    """Scenario tab: selecting our scenario draws its lanes, route, expert path and ego, and its scores."""
    from hydra.utils import instantiate
    from nuplan.common.actor_state.vehicle_parameters import VehicleParameters
    from nuplan.planning.nuboard.tabs.scenario_tab import ScenarioTab
    from nuplan.planning.script.builders.scenario_building_builder import build_scenario_builder

    builder = build_scenario_builder(nuboard_cfg)
    vehicle: VehicleParameters = instantiate(nuboard_cfg.scenario_builder.vehicle_parameters)
    doc = Document()
    tab = ScenarioTab(doc=doc, experiment_file_data=experiment_file_data, vehicle_parameters=vehicle, scenario_builder=builder, async_rendering=False)
    tab.file_paths_on_change(experiment_file_data=experiment_file_data, experiment_file_active_index=[0])
    assert tab.scalar_scenario_type_select.options == ["", SCENARIO_TYPE]
    tab.scalar_scenario_type_select.value = SCENARIO_TYPE
    assert tab.scalar_log_name_select.options == ["", LOG_NAME]
    tab.scalar_log_name_select.value = LOG_NAME
    assert tab.scalar_scenario_name_select.options == ["", TOKEN]
    tab.scalar_scenario_name_select.value = TOKEN
    tab._scenario_modal_query_button_on_click()  # the "Search" button of the scenario modal
    assert _run_next_tick_callbacks(doc) > 0

    assert tab.planner_checkbox_group.labels == [PLANNER]
    assert tab.scenario_title_div.text == f"{SCENARIO_TYPE} - {LOG_NAME} - {TOKEN}"
    # per-metric scenario scores are the aggregator's values for this scenario
    scores = {d.metric_statistic_name: d.score for d in tab._scenario_metric_score_data[LOG_NAME][TOKEN]}
    row = aggregator_scores.set_index("scenario").loc[TOKEN]
    for name in ("drivable_area_compliance", "no_ego_at_fault_collisions", "ego_progress_along_expert_route", "score"):
        assert scores[name] == pytest.approx(row[name], abs=1e-4), name  # nuBoard rounds to 4 decimals

    (figure,) = tab.simulation_tile.figures
    assert figure.planner_name == PLANNER
    scenario = SyntheticScenario.from_reference(SCENARIO_TYPE, SEED)  # what the log's scenario must be
    assert figure.scenario.token == TOKEN
    assert len(figure.simulation_history.data) == scenario.get_number_of_iterations() - 1

    # ego: its box at frame 0 is the scenario's initial ego state (the simulation starts from it)
    ego_data = figure.ego_state_plot.plot.data_source.data
    start = scenario.get_ego_state_at_iteration(0)
    np.testing.assert_allclose([ego_data["center_x"][0], ego_data["center_y"][0]], [start.center.x, start.center.y], atol=1e-6)
    ego_box = _polygons(ego_data["xs"], ego_data["ys"])[0]
    assert ego_box.area == pytest.approx(vehicle.length * vehicle.width, rel=1e-6)

    # expert trajectory: every iteration of the scenario, starting where the ego starts
    expert = figure.expert_trajectory_plot.data_source.data
    assert len(expert["xs"]) == scenario.get_number_of_iterations()
    assert (expert["xs"][0], expert["ys"][0]) == pytest.approx((start.center.x, start.center.y))

    # map: lanes near the ego as the core map has them; the route highlight covers the ego's start
    polys: Dict[str, List[shapely.Polygon]] = {
        layer: _polygons(plot.data_source.data["xs"], plot.data_source.data["ys"]) for layer, plot in figure.map_polygon_plots.items()
    }
    road_map = scenario.log.map
    center = np.array([start.center.x, start.center.y])
    radius = 300.0  # SimulationTile's default map radius
    inner = road_map.lanes_in_radius(center, radius - 2.0, include_connectors=False)
    outer = road_map.lanes_in_radius(center, radius + 2.0, include_connectors=False)
    assert len(inner) <= len(polys["LANE"]) <= len(outer) and len(inner) > 0
    lanes = shapely.union_all(polys["LANE"])
    assert lanes.contains(shapely.Point(center))
    assert shapely.union_all(polys["ROADBLOCK"]).contains(shapely.Point(center))
    assert lanes.intersection(ego_box).area > 0.9 * ego_box.area
    lane_lines = figure.map_line_plots["LANE"].data_source.data["xs"]
    assert len(lane_lines) == len(polys["LANE"])
    # the ego/expert state panels were drawn (not the "no data" placeholder)
    assert tab.ego_expert_states_layout.children[0] is not tab._default_ego_expert_states_div


def test_nuboard_map_factory_opens_the_simulated_map(tmp_path) -> None:
    """The map factory of the builder nuBoard instantiates (it never calls get_scenarios) opens the
    map named by the logged scenario, and names the problem for a map of no candidate scenario."""
    from nuplan.planning.script.builders.scenario_building_builder import build_scenario_builder

    builder = build_scenario_builder(_compose_nuboard(tmp_path))  # the builder does not read simulation_path
    map_name = SyntheticScenario.from_reference(SCENARIO_TYPE, SEED).map_api.map_name
    assert builder.get_map_factory().build_map_from_name(map_name).map_name == map_name
    with pytest.raises(MapsDBError, match="not the map of any"):
        builder.get_map_factory().build_map_from_name("straight_road-00000000")
