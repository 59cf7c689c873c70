"""``betop pdm_score`` / ``betop mine`` and the mined ``inter`` suite: PDMScore through the runner."""

import csv

import pytest
import yaml

from betop_planner.app.cli import main
from betop_planner.evaluation.inter_mining import is_inter
from betop_planner.evaluation.pdm_score import pdm_score_scenarios
from betop_planner.planners.constant_acceleration import ConstantAccelerationPlanner
from betop_planner.scenarios import suites

SCENARIOS = "zipper_merge:10000,stop_and_go:10003"


def _read_csv(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def test_pdm_score_command_matches_the_in_process_scores_and_resumes(tmp_path, capsys):
    out = tmp_path / "pdms"
    args = ["pdm_score", "planner=constant_acceleration", f"scenarios={SCENARIOS}", "workers=1", f"output_dir={out}"]
    assert main(args) == 0
    assert "PDMS" in capsys.readouterr().out
    rows = {r["scenario"]: r for r in _read_csv(out / "scenario_metrics.csv")}
    direct = pdm_score_scenarios([("zipper_merge", 10000), ("stop_and_go", 10003)], ConstantAccelerationPlanner)
    for d in direct:
        row = rows[f"{d['scenario_type']}/{d['seed']}"]
        assert row["challenge"] == "pdm_score_v1.0"
        for key in ("score", "nc", "dac", "ddc", "ttc", "c", "ep"):
            assert float(row[key]) == pytest.approx(float(d[key]), abs=1e-12), key
    # a rerun reads the stored rows back (same numbers, nothing recomputed)
    stored = sorted(p.stat().st_mtime_ns for p in out.rglob("*.json") if p.name != "metrics_summary.json")
    assert main(args) == 0
    again = sorted(p.stat().st_mtime_ns for p in out.rglob("*.json") if p.name != "metrics_summary.json")
    assert again == stored


def test_pdm_score_versions_are_separate_runs(tmp_path, capsys):
    for version in ("v1.0", "v1.1"):
        assert (
            main(["pdm_score", "planner=idm", "scenarios=cut_in:10000", f"version={version}", "workers=1", f"output_dir={tmp_path / version}"]) == 0
        )
    v10, v11 = (_read_csv(tmp_path / v / "scenario_metrics.csv")[0] for v in ("v1.0", "v1.1"))
    assert v10["challenge"] == "pdm_score_v1.0" and v11["challenge"] == "pdm_score_v1.1"
    assert main(["pdm_score", "planner=idm", "scenarios=cut_in:10000", "version=v9", f"output_dir={tmp_path / 'bad'}"]) == 2


def test_mine_writes_a_list_that_meets_the_criterion(tmp_path, capsys):
    out = tmp_path / "mined.yaml"
    pool = "zipper_merge:10000-10003"
    assert main(["mine", f"scenarios={pool}", "workers=1", f"output_dir={tmp_path / 'rows'}", f"out={out}"]) == 0
    doc = yaml.safe_load(out.read_text())
    assert doc["num_candidates"] == 4 and doc["gamma"] == 0.1
    cav = {int(r["seed"]): float(r["score"]) for r in _read_csv(tmp_path / "rows" / "constant_acceleration" / "scenario_metrics.csv")}
    expert = {int(r["seed"]): float(r["score"]) for r in _read_csv(tmp_path / "rows" / "log_replay" / "scenario_metrics.csv")}
    mined = {int(e["seed"]) for e in doc["scenarios"]}
    # the expert is scored exactly where constant acceleration fails (the criterion is a conjunction)
    assert set(expert) == {s for s in cav if cav[s] < 0.1}
    assert mined == {s for s in expert if is_inter(cav[s], expert[s])}
    assert mined, "the pool was chosen to hold at least one interactive zipper merge"


def test_mined_suite_reads_the_shipped_list_and_names_a_missing_one(tmp_path, monkeypatch):
    listed = tmp_path / "list.yaml"
    listed.write_text(yaml.safe_dump({"scenarios": [{"scenario_type": "cut_in", "seed": 10003}, {"scenario_type": "stop_and_go", "seed": 10001}]}))
    monkeypatch.setitem(suites.MINED_SUITES, "inter", listed)
    assert suites.suite("inter") == [("cut_in", 10003), ("stop_and_go", 10001)]
    assert suites.suite("inter", types=["stop_and_go"]) == [("stop_and_go", 10001)]
    monkeypatch.setitem(suites.MINED_SUITES, "inter", tmp_path / "absent.yaml")
    with pytest.raises(suites.SuiteError, match="absent.yaml"):
        suites.suite("inter")
    listed.write_text("just: text\n")
    monkeypatch.setitem(suites.MINED_SUITES, "inter", listed)
    with pytest.raises(suites.SuiteError, match="not a mined list"):
        suites.suite("inter")


def test_inter_pool_is_held_out_from_training_seeds():
    pool = set(suites.suite("inter_pool"))
    assert not pool & set(suites.suite("train")) and not pool & set(suites.suite("val"))
    assert set(suites.suite("test")) <= pool
