"""PDMScore: versions, log replay vs constant velocity, CSV output."""

from __future__ import annotations

import csv

import numpy as np
import pytest
from metrics_fixtures import DT, TOTAL_STEPS, constant_speed_ego, ego_from_xy, make_log, moving_track, straight_map, tracks

from betop_planner.common.state import NUM_HISTORY_STEPS, AgentType, EgoIndex
from betop_planner.evaluation.pdm_score import PDMScoreVersion, pdm_score_log, pdm_score_scenarios, scorer_config
from betop_planner.planners.baselines import ConstantVelocityPlanner, LogReplayPlanner, straight_line_trajectory


def braking_expert(x0: float = 50.0, speed: float = 10.0, brake_at_s: float = 0.0, decel: float = 2.5) -> np.ndarray:
    """Cruise until ``brake_at_s`` after iteration 0, then brake to a stop and stand."""
    t = (np.arange(TOTAL_STEPS) - NUM_HISTORY_STEPS) * DT
    v = np.where(t < brake_at_s, speed, np.maximum(speed - decel * (t - brake_at_s), 0.0))
    x = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * DT)])
    x += x0 - x[NUM_HISTORY_STEPS]
    states = ego_from_xy(np.stack([x, np.zeros_like(x)], -1))
    states[:, EgoIndex.VX] = v
    return states


def stopped_car_log(scenario_id: str = "stopped_car/0", brake_at_s: float = 0.0, car_x: float = 78.8):
    """Ego at 10 m/s brakes (2.5 m/s^2) for a car standing in its lane; its rear is 2.5 m past ego's stop."""
    expert = braking_expert(brake_at_s=brake_at_s)
    car = moving_track(car_x, 0.0, 0.0, num_steps=TOTAL_STEPS)
    return make_log(straight_map(), expert, tracks([car], [int(AgentType.VEHICLE)]), scenario_id, "stopped_car")


def free_road_log(scenario_id: str = "free/0"):
    return make_log(straight_map(), constant_speed_ego(50.0, 10.0, t0=NUM_HISTORY_STEPS), None, scenario_id, "free")


def test_version_definitions():
    v10, v11 = scorer_config("v1.0"), scorer_config(PDMScoreVersion.V1_1)
    assert v10.driving_direction_multiplier and v10.progress_distance_threshold == 0.1
    assert not v11.driving_direction_multiplier and v11.driving_direction_weight == 0.0
    assert v11.progress_distance_threshold == 5.0
    assert v10.driving_direction_horizon_s == v11.driving_direction_horizon_s == 1.0
    with pytest.raises(ValueError, match="unknown PDMScore version"):
        PDMScoreVersion.parse("v9")


def test_log_replay_high_constant_velocity_crashes():
    log = stopped_car_log()
    expert = pdm_score_log(log, LogReplayPlanner())
    assert expert["nc"] == 1.0 and expert["score"] >= 0.9
    cv = pdm_score_log(log, ConstantVelocityPlanner())
    assert cv["nc"] == 0.0 and cv["score"] == 0.0
    free = pdm_score_log(free_road_log(), ConstantVelocityPlanner())
    assert free["score"] >= 0.9


class _StandStill(ConstantVelocityPlanner):
    """Plans to stay where it is (zero speed along its heading)."""

    def compute_planner_trajectory(self, current_input):
        scene = current_input.scene
        return straight_line_trajectory(scene.ego_state, np.zeros(80), scene.time_s, DT)


def test_same_run_differs_between_versions_only_in_the_defined_ways():
    log = free_road_log()
    a = pdm_score_log(log, LogReplayPlanner(), "v1.0")
    b = pdm_score_log(log, LogReplayPlanner(), "v1.1")
    assert a == pytest.approx(b)  # no DDC violation, progress far above 5 m: both definitions agree
    # A creeping scene: the reference (the expert at 0.5 m/s) progresses ~2 m in 4 s, between the
    # versions' thresholds. v1.0 (0.1 m) normalises EP, so standing still scores a low EP; v1.1 (5 m)
    # does not, so EP is 1. Every other sub-score is the same.
    slow = make_log(straight_map(), constant_speed_ego(50.0, 0.5, t0=NUM_HISTORY_STEPS), None, "slow/0", "slow")
    v10 = pdm_score_log(slow, _StandStill(), "v1.0", reference=LogReplayPlanner())
    v11 = pdm_score_log(slow, _StandStill(), "v1.1", reference=LogReplayPlanner())
    assert v10["ep"] < 0.5 and v11["ep"] == 1.0  # (the tracker still rolls a little while it brakes)
    assert v10["score"] == pytest.approx((5 * v10["ep"] + 5 * v10["ttc"] + 2 * v10["c"]) / 12)
    assert v11["score"] == pytest.approx((5 + 5 * v11["ttc"] + 2 * v11["c"]) / 12) and v11["score"] > v10["score"] + 0.2
    assert {k: v for k, v in v10.items() if k not in ("ep", "score")} == {k: v for k, v in v11.items() if k not in ("ep", "score")}


@pytest.mark.slow
def test_log_replay_on_synthetic_scenarios():
    rows = pdm_score_scenarios([("stop_and_go", 10000), ("cut_in", 10000)], LogReplayPlanner, "v1.0")
    assert all(r["error"] == "" for r in rows)
    assert min(r["score"] for r in rows) >= 0.8


def test_csv_rows_written_atomically(tmp_path):
    logs = {"stopped_car": stopped_car_log, "free": free_road_log}
    out = tmp_path / "pdm.csv"
    rows = pdm_score_scenarios(
        [("stopped_car", 0), ("free", 0)],
        ConstantVelocityPlanner,
        "v1.1",
        out,
        log_factory=lambda spec: logs[spec.scenario_type](f"{spec.scenario_type}/{spec.seed}"),
    )
    with open(out) as f:
        read = list(csv.DictReader(f))
    assert [r["scenario_id"] for r in read] == ["stopped_car/0", "free/0"]
    assert float(read[0]["score"]) == rows[0]["score"] == 0.0
    assert read[1]["version"] == "v1.1" and read[1]["planner"] == "constant_velocity"
    assert set(read[0]) >= {"nc", "dac", "ddc", "ttc", "c", "ep", "score"}
    assert [p.name for p in tmp_path.iterdir()] == ["pdm.csv"]  # no temporary files left


class _Broken(ConstantVelocityPlanner):
    def compute_planner_trajectory(self, current_input):
        raise RuntimeError("boom")


def test_failing_planner_scores_zero_with_the_reason():
    rows = pdm_score_scenarios([("free", 0)], _Broken, "v1.0", log_factory=lambda spec: free_road_log())
    assert rows[0]["score"] == 0.0 and rows[0]["nc"] == 0.0
    assert "RuntimeError: boom" in rows[0]["error"]
