"""PDMScore and Test14-Inter mining over nuPlan scenarios (betop_planner.nuplan.plugin.pdm_score), run on
the synthetic nuPlan scenario builder and checked against the core's PDMScore of the same logs.

Every test skips (with the reason) when the nuPlan devkit is not importable.
"""

from __future__ import annotations

import csv
import dataclasses
from pathlib import Path

import pytest

pytest.importorskip("nuplan", reason="nuPlan devkit not installed (see docs/nuplan.md); nuPlan PDMScore tests need it")
pytest.importorskip("geopandas", reason="nuPlan devkit runtime dependencies missing (see docs/nuplan.md)")

from model_fixtures import TINY_PLANNER_MODEL  # noqa: E402
from nuplan.planning.scenario_builder.scenario_filter import ScenarioFilter  # noqa: E402
from nuplan.planning.utils.multithreading.worker_sequential import Sequential  # noqa: E402

from betop_planner.common.state import NUM_FUTURE_STEPS, NUM_HISTORY_STEPS  # noqa: E402
from betop_planner.evaluation.inter_mining import is_inter  # noqa: E402
from betop_planner.evaluation.pdm_score import SUB_SCORES, pdm_score_log  # noqa: E402
from betop_planner.nuplan.conversions import ego_state_to_array  # noqa: E402
from betop_planner.nuplan.plugin.map_api import RoadMapCache  # noqa: E402
from betop_planner.nuplan.plugin.pdm_score import (  # noqa: E402
    PDM_LOG_CONFIG,
    NuPlanScoringError,
    build_nuplan_scenarios,
    check_tokens_found,
    csv_path,
    main,
    mine_scenarios,
    parse_arguments,
    read_rows,
    score_scenarios,
    with_betop_search_path,
)
from betop_planner.nuplan.plugin.scenario_log import scenario_to_log  # noqa: E402
from betop_planner.nuplan.world.scenario_builder import ScenarioSelectionError, SyntheticScenarioBuilder  # noqa: E402
from betop_planner.planners.interface import AbstractPlanner as CoreAbstractPlanner  # noqa: E402
from betop_planner.planners.registry import build_planner, register_planner  # noqa: E402
from betop_planner.scenarios import generate  # noqa: E402

pytestmark = pytest.mark.nuplan

# zipper_merge/10000: a constant-acceleration ego runs into the merging car while the expert does not
REFS = [("zipper_merge", 10000), ("cut_in", 10000), ("unprotected_left_turn", 10000)]
CANDIDATES = ",".join(f"{t}:{s}" for t, s in REFS)
TOKENS = [f"{t}-{s:04d}" for t, s in REFS]


def _filter(**changes) -> ScenarioFilter:
    """:return: a nuPlan filter selecting every candidate, with ``changes`` applied."""
    base = dict(
        scenario_types=None,
        scenario_tokens=None,
        log_names=None,
        map_names=None,
        num_scenarios_per_type=None,
        limit_total_scenarios=None,
        timestamp_threshold_s=None,
        ego_displacement_minimum_m=None,
        expand_scenarios=False,
        remove_invalid_goals=False,
        shuffle=False,
    )
    base.update(changes)
    return ScenarioFilter(**base)


@pytest.fixture(scope="module")
def scenarios():
    """:return: the synthetic nuPlan scenarios of :data:`REFS`."""
    return SyntheticScenarioBuilder(scenarios=CANDIDATES).get_scenarios(_filter(), Sequential())


@pytest.fixture(scope="module")
def logs():
    """:return: token -> the core log of the same scenario."""
    return {tok: generate(*ref) for tok, ref in zip(TOKENS, REFS)}


class _RaisingPlanner(CoreAbstractPlanner):
    """A core planner whose every step raises."""

    def name(self) -> str:
        return "raising"

    def initialize(self, initialization) -> None:
        pass

    def compute_planner_trajectory(self, current_input):
        raise RuntimeError("boom on purpose")


def _core_row(log, planner: str, version: str):
    return pdm_score_log(log, build_planner(planner), version)


# ------------------------------------------------------------------------------------- conversion
def test_scenario_becomes_a_short_core_log(scenarios, logs) -> None:
    """2 s past, present and 8 s future of ego and agents, iteration 0 at the present, same route;
    the map region comes from the shared cache and is reused by a second conversion."""
    scenario = scenarios[1]
    maps = RoadMapCache()
    log = scenario_to_log(scenario, PDM_LOG_CONFIG, maps)
    assert scenario_to_log(scenario, PDM_LOG_CONFIG, maps).map is log.map and maps.num_builds == 1
    assert log.traffic_lights.status.shape[0] == log.num_steps
    core = logs[scenario.token]
    assert log.scenario_id == scenario.token and log.num_iterations == 1 and log.num_history == NUM_HISTORY_STEPS
    assert log.num_steps == NUM_HISTORY_STEPS + 1 + NUM_FUTURE_STEPS
    k = core.step_index(0)
    assert abs(log.ego - core.ego[k - NUM_HISTORY_STEPS : k + NUM_FUTURE_STEPS + 1]).max() < 1e-9
    assert abs(log.ego[NUM_HISTORY_STEPS] - ego_state_to_array(scenario.get_ego_state_at_iteration(0))).max() < 1e-12
    assert scenario.map_layers.core_route(list(log.route_roadblock_ids)) == list(core.route_roadblock_ids)
    # every agent the core log holds inside the window is there, with the same states
    window = core.agents.slice_time(k - NUM_HISTORY_STEPS, k + NUM_FUTURE_STEPS + 1)
    seen = window.select(window.valid.any(axis=1))
    order = {tok: n for n, tok in enumerate(log.agents.ids)}
    assert set(order) == set(seen.ids)
    for n, tok in enumerate(seen.ids):
        valid = seen.valid[n]
        assert (log.agents.valid[order[tok]] == valid).all()
        assert abs(log.agents.states[order[tok]][valid] - seen.states[n][valid]).max() < 1e-9


# ---------------------------------------------------------------------------------------- scoring
@pytest.mark.parametrize("planner", ["pdm_closed", "constant_acceleration"])
def test_nuplan_path_scores_like_the_core_path(scenarios, logs, planner, tmp_path) -> None:
    """Per scenario and sub-score, the nuPlan path reproduces the core PDMScore of the same log."""
    rows = score_scenarios(scenarios, planner, {}, "v1.0", csv_path(tmp_path, planner, "v1.0"))
    assert [r["token"] for r in rows] == TOKENS
    for row in rows:
        assert row["error"] == "" and row["planner"] == planner and row["version"] == "v1.0"
        core = _core_row(logs[row["token"]], planner, "v1.0")
        for key in SUB_SCORES:
            assert row[key] == pytest.approx(core[key], abs=1e-6), (row["token"], key)
    # the table on disk holds the same numbers
    on_disk = read_rows(csv_path(tmp_path, planner, "v1.0"))
    assert [(r["token"], r["score"]) for r in on_disk] == [(r["token"], r["score"]) for r in rows]


def test_versions_differ_as_defined(scenarios) -> None:
    """v1.0 multiplies by DDC; v1.1 does not (weight 0) and only moves EP's threshold."""
    rows = {v: score_scenarios(scenarios, "pdm_closed", {}, v) for v in ("v1.0", "v1.1")}
    for a, b in zip(rows["v1.0"], rows["v1.1"]):
        for key in ("nc", "dac", "ddc", "ttc", "c"):
            assert a[key] == b[key], key
        weighted = lambda r: (5 * r["ep"] + 5 * r["ttc"] + 2 * r["c"]) / 12  # noqa: E731
        assert a["score"] == pytest.approx(a["nc"] * a["dac"] * a["ddc"] * weighted(a))
        assert b["score"] == pytest.approx(b["nc"] * b["dac"] * weighted(b))
    with pytest.raises(ValueError, match="v2.0"):
        score_scenarios(scenarios, "pdm_closed", {}, "v2.0")


def test_table_resumes_and_rescores_errors(scenarios, tmp_path) -> None:
    """Rows already in the table are kept, rows with an error are scored again, resume=False redoes all."""
    path = csv_path(tmp_path, "constant_acceleration", "v1.1")
    first = score_scenarios(scenarios, "constant_acceleration", {}, "v1.1", path)
    with path.open(newline="") as f:
        rows = list(csv.DictReader(f))
    rows[0]["score"] = "0.123"  # a kept row shows its edited value
    rows[1]["error"] = "RuntimeError: earlier crash"
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    resumed = score_scenarios(scenarios, "constant_acceleration", {}, "v1.1", path)
    assert resumed[0]["score"] == 0.123
    assert resumed[1]["error"] == "" and resumed[1]["score"] == pytest.approx(first[1]["score"])
    fresh = score_scenarios(scenarios, "constant_acceleration", {}, "v1.1", path, resume=False)
    assert fresh[0]["score"] == pytest.approx(first[0]["score"])
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


def test_failures_become_rows_and_bad_arguments_raise(scenarios, tmp_path) -> None:
    """A planner step that raises scores 0 with its error; a planner that cannot be built, bad workers
    and duplicate tokens raise before anything is scored."""
    register_planner("_test_raising_nuplan_pdm", lambda **kw: _RaisingPlanner(), overwrite=True)
    rows = score_scenarios(scenarios[:2], "_test_raising_nuplan_pdm", {}, "v1.0")
    assert [r["score"] for r in rows] == [0.0, 0.0] and all("boom on purpose" in r["error"] for r in rows)
    with pytest.raises(ValueError, match="missing.pt"):
        score_scenarios(scenarios[:1], "betop", {"checkpoint": str(tmp_path / "missing.pt")}, "v1.0")
    with pytest.raises(NuPlanScoringError, match="workers"):
        score_scenarios(scenarios, "pdm_closed", workers=0)
    with pytest.raises(NuPlanScoringError, match="more than once"):
        score_scenarios([scenarios[0], scenarios[0]], "pdm_closed")


# ------------------------------------------------------------------------------------------ mining
@pytest.mark.slow
def test_mined_filter_matches_the_criterion_and_composes(scenarios, logs, tmp_path) -> None:
    """Mining keeps exactly the scenarios the core criterion keeps; the YAML loads as a scenario_filter."""
    mined, path = mine_scenarios(scenarios, tmp_path, "v1.0", filter_name="inter_test")
    expected = [
        tok
        for tok in TOKENS
        if is_inter(_core_row(logs[tok], "constant_acceleration", "v1.0")["score"], _core_row(logs[tok], "log_replay", "v1.0")["score"])
    ]
    assert mined == expected and mined  # the candidates hold at least one interactive scenario
    assert path == tmp_path / "scenario_filter" / "inter_test.yaml"
    assert (tmp_path / "pdm_score_log_replay_v1.0.csv").is_file()
    loaded = build_nuplan_scenarios(
        [
            f"hydra.searchpath=[pkg://nuplan.planning.script.config.common,pkg://nuplan.planning.script.experiments,file://{tmp_path}]",
            "scenario_builder=betop_synthetic",
            f"scenario_builder.scenarios='{CANDIDATES}'",
            "scenario_filter=inter_test",
        ]
    )
    assert [s.token for s in loaded] == mined
    with pytest.raises(ValueError, match="gamma"):
        mine_scenarios(scenarios, tmp_path, gamma=0.7)


# ----------------------------------------------------------------------------- tokens and the CLI
def test_unknown_tokens_are_clear_errors(scenarios) -> None:
    """A token the builder did not return is named (the devkit's builder would drop it silently)."""
    with pytest.raises(NuPlanScoringError, match="cut_in-9999"):
        check_tokens_found(_filter(scenario_tokens=["cut_in-10000", "cut_in-9999"]), scenarios)
    with pytest.raises(NuPlanScoringError, match="nope"):
        check_tokens_found(_filter(scenario_tokens=[["some_log", "nope"]]), scenarios)
    check_tokens_found(_filter(scenario_tokens=[["betop_synthetic_cut_in", "cut_in-10000"]]), scenarios)
    with pytest.raises(ScenarioSelectionError, match="cut_in-9999"):  # the synthetic builder says so itself
        SyntheticScenarioBuilder(scenarios=CANDIDATES).get_scenarios(_filter(scenario_tokens=["cut_in-9999"]), Sequential())


def test_argument_parsing() -> None:
    """Own keys, planner fields and nuPlan overrides are told apart; bad arguments are named."""
    options, fields, overrides = parse_arguments(
        [
            "mode=mine",
            "planner=betop",
            "planner.checkpoint=/x.pt",
            "planner.cost.lambda_m=0.25",
            "version=v1.1",
            "output_dir=outputs/o",
            "workers=2",
            "scenario_builder=betop_synthetic",
            "scenario_filter=test14_inter",
        ]
    )
    assert options["mode"] == "mine" and options["workers"] == 2 and options["version"] == "v1.1"
    assert fields == {"checkpoint": "/x.pt", "cost": {"lambda_m": 0.25}}
    assert overrides == ["scenario_builder=betop_synthetic", "scenario_filter=test14_inter"]
    for bad, match in (
        (["output_dir=/o"], "scenario_builder"),
        (["scenario_builder=x"], "output_dir"),
        (["mode=fly", "output_dir=/o", "scenario_builder=x"], "mode"),
        (["output_dir=/o", "scenario_builder=x", "version=v9"], "v9"),
        (["oops"], "oops"),
    ):
        with pytest.raises(ValueError, match=match):
            parse_arguments(bad)
    # betop's configs join any search path given on the command line
    extended = with_betop_search_path(["hydra.searchpath=[file:///a]", "planner=x"])
    assert extended[0] == "hydra.searchpath=[file:///a,pkg://betop_planner.config.nuplan]"
    assert with_betop_search_path([])[0].endswith(",pkg://betop_planner.config.nuplan]")


@pytest.mark.slow
def test_command_line_scores_a_filter(logs, tmp_path) -> None:
    """``python -m betop_planner.nuplan.plugin.pdm_score`` end to end: the filter's token list selects one scenario."""
    args = [
        "planner=pdm_closed",
        "version=v1.1",
        f"output_dir={tmp_path}",
        "scenario_builder=betop_synthetic",
        f"scenario_builder.scenarios='{CANDIDATES}'",
        "scenario_filter=betop_synthetic_all",
        "scenario_filter.scenario_tokens=[cut_in-10000]",
    ]
    assert main(args) == 0
    rows = read_rows(csv_path(tmp_path, "pdm_closed", "v1.1"))
    assert [r["token"] for r in rows] == ["cut_in-10000"]
    assert rows[0]["score"] == pytest.approx(_core_row(logs["cut_in-10000"], "pdm_closed", "v1.1")["score"], abs=1e-6)


def test_learned_planner_scores_like_the_core_path(scenarios, logs, tmp_path) -> None:
    """BeTop (random tiny checkpoint) through the nuPlan path equals the core path on the same log."""
    torch = pytest.importorskip("torch")
    from betop_planner.model import BeTopNet, ModelConfig
    from betop_planner.model.checkpoint import save_checkpoint

    tiny = ModelConfig(**TINY_PLANNER_MODEL)
    torch.manual_seed(0)
    ckpt = save_checkpoint(tmp_path / "tiny.pt", BeTopNet(tiny).eval(), dataclasses.asdict(tiny), {"note": "test"})
    params = {"checkpoint": str(ckpt), "safety": {"imminent_distance": 0.0}, "strict": True}
    row = score_scenarios(scenarios[1:2], "betop", params, "v1.0")[0]
    assert row["error"] == ""
    core = pdm_score_log(logs[row["token"]], build_planner("betop", **params), "v1.0")
    for key in SUB_SCORES:
        assert row[key] == pytest.approx(core[key], abs=1e-5), key


def test_csv_path_names_planner_and_version(tmp_path) -> None:
    """:func:`csv_path` keeps planners and versions apart."""
    assert csv_path(tmp_path, "betop", "V1_1") == Path(tmp_path) / "pdm_score_betop_v1.1.csv"


@pytest.mark.slow
def test_worker_processes_give_the_same_table(scenarios, tmp_path) -> None:
    """workers=2 (spawned processes, one planner each) writes the rows the in-process run gives, in order."""
    parallel = score_scenarios(scenarios[:2], "pdm_closed", {}, "v1.0", csv_path(tmp_path, "pdm_closed", "v1.0"), workers=2)
    serial = score_scenarios(scenarios[:2], "pdm_closed", {}, "v1.0")
    assert [(r["token"], r["score"], r["error"]) for r in parallel] == [(r["token"], r["score"], r["error"]) for r in serial]
    assert [r["token"] for r in read_rows(csv_path(tmp_path, "pdm_closed", "v1.0"))] == TOKENS[:2]
