"""Rows, nuPlan's aggregation and atomic result files."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
from metrics_fixtures import NUM_HISTORY_STEPS, NUM_ITERATIONS, constant_speed_ego, make_history, make_log, straight_map

from betop_planner.metrics import aggregate, scenario_row, write_results
from betop_planner.metrics.report import ReportError

H, I = NUM_HISTORY_STEPS, NUM_ITERATIONS


def _rows():
    return [
        {"scenario": "a/0", "scenario_type": "a", "speed_limit_compliance": 1.0, "score": 0.9},
        {"scenario": "a/1", "scenario_type": "a", "speed_limit_compliance": 0.5, "score": 0.3},
        {"scenario": "b/0", "scenario_type": "b", "speed_limit_compliance": 0.0, "score": 0.0},
    ]


def test_aggregate_means_over_scenarios_and_types():
    agg = aggregate(_rows())
    assert agg["num_scenarios"] == 3
    assert agg["score"] == pytest.approx(0.4)  # mean of scenario scores, not of type means (0.3)
    assert agg["speed_limit_compliance"] == pytest.approx(0.5)
    assert agg["a/score"] == pytest.approx(0.6) and agg["b/score"] == 0.0
    assert agg["a/num_scenarios"] == 2


def test_aggregate_missing_values_divide_by_all_scenarios():
    rows = _rows()
    rows[2]["speed_limit_compliance"] = None
    assert aggregate(rows)["speed_limit_compliance"] == pytest.approx(1.5 / 3)


def test_aggregate_rejects_bad_rows():
    with pytest.raises(ReportError, match="zero"):
        aggregate([])
    with pytest.raises(ReportError, match="lacks 'score'"):
        aggregate([{"scenario": "x", "scenario_type": "a"}])


def test_write_results_atomic(tmp_path):
    log = make_log(straight_map(), constant_speed_ego(10.0, 10.0, t0=H))
    row = scenario_row(make_history(log, log.ego[H : H + I]))
    rows = [row, {**row, "scenario": "test/1", "score": 0.0}]
    csv_path, json_path = write_results(rows, tmp_path / "out")
    with open(csv_path) as f:
        read = list(csv.DictReader(f))
    assert [r["scenario"] for r in read] == ["test/0", "test/1"]
    assert float(read[0]["score"]) == pytest.approx(row["score"])
    data = json.loads(json_path.read_text())
    assert data["aggregate"]["score"] == pytest.approx(row["score"] / 2)
    assert len(data["scenarios"]) == 2
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == sorted([csv_path.name, json_path.name])
    # a second write replaces the files
    write_results(rows[:1], tmp_path / "out")
    assert json.loads(json_path.read_text())["aggregate"]["num_scenarios"] == 1
    assert np.isfinite(data["aggregate"]["ego_progress_along_expert_route"])
