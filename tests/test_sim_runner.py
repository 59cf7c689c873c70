"""Parallel resumable runner: resume, isolation of failures, determinism across worker counts."""

from __future__ import annotations

import json

import pytest
import sim_fixtures as sf

from betop_planner.history import Challenge
from betop_planner.sim.results_store import (
    LOCK_FILE,
    OWNER_FILE,
    FolderOwnedError,
    ResultsStore,
    ResultsStoreWarning,
    json_safe,
    row_filename,
    run_config_hash,
)
from betop_planner.sim.runner import RunnerError, ScenarioSpec, SimulationRun, run_scenarios, strip_timings

SPECS = [("cruise", 0), ("cruise", 1), ("stopper", 2), ("crasher", 3), ("broken", 4)]


class CountingLogFactory:
    """Counts the logs it builds (in-process runs only)."""

    def __init__(self) -> None:
        self.built: list = []

    def __call__(self, spec):
        self.built.append(spec.scenario_id)
        return sf.log_from_spec(spec)


def _run(out_dir, workers=1, log_factory=sf.log_from_spec, **kwargs):
    return run_scenarios(
        SPECS,
        SimulationRun(
            sf.make_planner,
            Challenge.CLOSED_LOOP_NONREACTIVE,
            out_dir,
            workers=workers,
            log_factory=log_factory,
            score_fn=sf.score,
            controller_factory=sf.make_controller,
            progress=False,
            **kwargs,
        ),
    )


def test_rows_isolate_errors_and_planner_failures(tmp_path):
    rows = _run(tmp_path)
    by_id = {r["scenario_id"]: r for r in rows}
    assert [r["scenario_id"] for r in rows] == [ScenarioSpec(*s).scenario_id for s in SPECS]
    ok = by_id["cruise/0000"]
    assert ok["status"] == "ok" and ok["failure"] is None and ok["error"] is None
    assert ok["planner"] == "scenario_aware" and ok["challenge"] == "closed_loop_nonreactive_agents"
    assert ok["scenario_type"] == "cruise" and ok["seed"] == 0
    assert ok["num_planner_calls"] == 39
    assert ok["metrics"]["progress_m"] == pytest.approx(8.0 * 3.9)
    assert ok["metrics"]["never"] is None  # non-finite metric values are stored as null
    assert 0.0 <= ok["latency_p50_ms"] <= ok["latency_p95_ms"]
    assert by_id["stopper/0002"]["metrics"]["progress_m"] == 0.0
    crash = by_id["crasher/0003"]
    assert crash["status"] == "planner_failure"
    assert crash["failure"] == "iteration 7: planner raised RuntimeError: planner bug"
    assert crash["metrics"]["final_speed"] == 0.0  # scored on the emergency-braked run
    broken = by_id["broken/0004"]
    assert broken["status"] == "error" and "generator bug" in broken["error"] and broken["metrics"] == {}
    assert broken["planner"] == "scenario_aware"


def test_resume_recomputes_only_missing_rows_and_gives_identical_rows(tmp_path):
    factory = CountingLogFactory()
    first = _run(tmp_path, log_factory=factory)
    assert len(factory.built) == len(SPECS)
    store = ResultsStore(tmp_path)
    untouched = store.path("cruise/0000").read_text()
    store.path("stopper/0002").unlink()
    factory.built.clear()
    second = _run(tmp_path, log_factory=factory)
    # the deleted row and the error row (errors are retried) are rebuilt, nothing else
    assert sorted(factory.built) == ["broken/0004", "stopper/0002"]
    assert [strip_timings(r) for r in second] == [strip_timings(r) for r in first]
    assert store.path("cruise/0000").read_text() == untouched
    # no temporary leftovers: the only hidden files are the folder's owner record and lock
    assert not list(tmp_path.glob("*.tmp")) and {p.name for p in tmp_path.glob(".*")} <= {OWNER_FILE, LOCK_FILE}


def test_changed_configuration_is_refused_and_overwrite_or_no_resume_recomputes_everything(tmp_path):
    factory = CountingLogFactory()
    _run(tmp_path, log_factory=factory)
    factory.built.clear()
    with pytest.raises(FolderOwnedError, match=r"differ in checkpoint \('v2' here, absent there\).*overwrite=true"):
        _run(tmp_path, log_factory=factory, run_config={"checkpoint": "v2"})
    assert factory.built == []  # refused before any scenario
    _run(tmp_path, log_factory=factory, run_config={"checkpoint": "v2"}, overwrite=True)
    assert len(factory.built) == len(SPECS)
    factory.built.clear()
    _run(tmp_path, log_factory=factory, run_config={"checkpoint": "v2"}, resume=False)
    assert len(factory.built) == len(SPECS)


def test_two_workers_give_the_same_rows_as_one(tmp_path):
    serial = _run(tmp_path / "serial", workers=1)
    parallel = _run(tmp_path / "parallel", workers=2)
    assert [strip_timings(r) for r in parallel] == [strip_timings(r) for r in serial]


def test_a_planner_that_cannot_be_built_fails_every_row_without_crashing(tmp_path):
    run = SimulationRun(_broken_planner_factory, "cls_nr", tmp_path, log_factory=sf.log_from_spec, score_fn=sf.score, progress=False)
    rows = run_scenarios(SPECS[:2], run)
    assert [r["status"] for r in rows] == ["error", "error"]
    assert all("building the planner" in r["error"] and "no weights" in r["error"] for r in rows)


def _broken_planner_factory():
    raise FileNotFoundError("no weights")


def test_bad_arguments_raise(tmp_path):
    with pytest.raises(RunnerError, match="more than once"):
        run_scenarios([("a", 1), ("a", 1)], SimulationRun(sf.make_planner, "cls_nr", tmp_path, progress=False))
    with pytest.raises(RunnerError, match="workers"):
        run_scenarios([("a", 1)], SimulationRun(sf.make_planner, "cls_nr", tmp_path, workers=0, progress=False))
    with pytest.raises(RunnerError, match="seed"):
        ScenarioSpec("a", -1)
    with pytest.raises(RunnerError, match="pair"):
        ScenarioSpec.coerce("a")


def test_results_store_round_trip_and_hash():
    assert row_filename("cut in/0003") == "cut_in__0003.json"
    assert run_config_hash({"a": 1, "b": [1, 2]}) == run_config_hash({"b": [1, 2], "a": 1})
    assert run_config_hash({"a": 1}) != run_config_hash({"a": 2})
    cleaned = json_safe({"x": float("nan"), "y": [float("inf"), 1.5]})
    assert cleaned == {"x": None, "y": [None, 1.5]}
    json.dumps(cleaned, allow_nan=False)


def test_store_ignores_damaged_and_foreign_rows(tmp_path):
    store = ResultsStore(tmp_path)
    store.write({"scenario_id": "a/0001", "config_hash": "h1", "status": "ok", "metrics": {"score": 0.5}})
    assert store.read("a/0001", "h1")["config_hash"] == "h1"
    assert store.read("a/0001", "other") is None
    store.path("b/0002").write_text("{not json")
    with pytest.warns(ResultsStoreWarning, match="b__0002.json"):
        assert store.read("b/0002") is None
    with pytest.warns(ResultsStoreWarning):
        assert [r["scenario_id"] for r in store.load_all()] == ["a/0001"]


@pytest.mark.slow
def test_defaults_generate_and_score_a_synthetic_scenario(tmp_path):
    generator = pytest.importorskip("betop_planner.scenarios.generator")
    pytest.importorskip("betop_planner.metrics")
    pytest.importorskip("betop_planner.control.controller")
    from betop_planner.planners.baselines import ConstantVelocityPlanner

    scenario_type = sorted(generator.SCENARIO_TYPES)[0]
    rows = run_scenarios([(scenario_type, 0)], SimulationRun(ConstantVelocityPlanner, "cls_nr", tmp_path, progress=False))
    row = rows[0]
    assert row["status"] in ("ok", "planner_failure"), row["error"]
    assert row["num_planner_calls"] == 149
    assert "score" in row["metrics"] and 0.0 <= row["metrics"]["score"] <= 1.0


def _off_road_idm_planner():
    from betop_planner.planners.idm_planner import IDMPlanner

    class BrokenStepIDM(IDMPlanner):
        def _plan(self, scene):  # every step raises: the planner's guard brakes instead
            raise RuntimeError("no path")

    return BrokenStepIDM()


def test_rows_count_the_planners_own_fallbacks(tmp_path):
    rows = run_scenarios(
        SPECS[:1],
        SimulationRun(
            _off_road_idm_planner,
            Challenge.CLOSED_LOOP_NONREACTIVE,
            tmp_path,
            log_factory=sf.log_from_spec,
            score_fn=sf.score,
            controller_factory=sf.make_controller,
            progress=False,
        ),
    )
    assert rows[0]["status"] == "ok" and rows[0]["planner_fallbacks"] == rows[0]["num_planner_calls"] > 0
    normal = _run(tmp_path / "normal")
    assert all(r["planner_fallbacks"] in (None, 0) for r in normal if r["status"] == "ok")


def test_only_reactive_folders_name_the_reactive_agents_version(tmp_path) -> None:
    """A change of the IDM agents recomputes CLS-R rows and leaves the other challenges' hashes alone."""
    import dataclasses

    from betop_planner.sim.engine import SimulatorConfig
    from betop_planner.sim.idm_agents import IDM_AGENTS_VERSION, IDMAgentsConfig

    configs = {c: SimulationRun(sf.make_planner, c, tmp_path, progress=False).config() for c in ("cls_nr", "cls_r", "ols")}
    assert configs["cls_r"]["idm_agents_version"] == IDM_AGENTS_VERSION
    assert "idm_agents_version" not in configs["cls_nr"] and "idm_agents_version" not in configs["ols"]
    # an option added later is out of the repr at its default (the folders' hash is unchanged) and in it when set
    assert "nuplan_starting_segment" not in repr(IDMAgentsConfig())
    nuplan_start = SimulatorConfig(idm=IDMAgentsConfig(nuplan_starting_segment=True))
    run = dataclasses.replace(SimulationRun(sf.make_planner, "cls_r", tmp_path, progress=False), simulator_config=nuplan_start)
    assert run_config_hash(run.config()) != run_config_hash(configs["cls_r"])
