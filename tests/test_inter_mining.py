"""Test14-Inter mining criterion, its output file and the constant-acceleration planner."""

from __future__ import annotations

import json

import numpy as np
import pytest
from test_pdm_score_metric import free_road_log, stopped_car_log

from betop_planner.common.state import EgoIndex
from betop_planner.evaluation.inter_mining import MiningError, is_inter, mine_inter, read_mined, select_inter, write_mined
from betop_planner.planners.constant_acceleration import ConstantAccelerationPlanner, constant_acceleration_speeds
from betop_planner.planners.interface import PlannerInput
from betop_planner.planners.registry import build_planner


def test_criterion_on_hand_made_tables():
    cav = {("a", 0): 0.05, ("a", 1): 0.10, ("b", 0): 0.0, ("b", 1): 0.02, ("c", 0): 0.5}
    expert = {("a", 0): 0.95, ("a", 1): 0.99, ("b", 0): 0.90, ("b", 1): 0.89, ("c", 0): 1.0}
    # strict "<" on CAV, ">=" on the expert
    assert select_inter(cav, expert) == [("a", 0), ("b", 0)]
    assert select_inter(cav, expert, gamma=0.2) == [("a", 0), ("a", 1), ("b", 0), ("b", 1)]
    assert is_inter(0.0, 1.0) and not is_inter(0.1, 1.0) and not is_inter(0.0, 0.899)


def test_bad_tables_and_gamma():
    with pytest.raises(MiningError, match="disagree"):
        select_inter({("a", 0): 0.0}, {("a", 1): 1.0})
    with pytest.raises(MiningError, match="gamma"):
        is_inter(0.0, 1.0, gamma=0.6)


@pytest.mark.parametrize("suffix", [".json", ".yaml"])
def test_written_list_records_the_criterion(tmp_path, suffix):
    path = write_mined(tmp_path / f"inter{suffix}", [("cut_in", 3)], "v1.0", 0.1, {("cut_in", 3): 0.0}, {("cut_in", 3): 0.97})
    assert read_mined(path) == [("cut_in", 3)]
    text = path.read_text()
    assert "PDMScore(constant_acceleration) < 0.1" in text and "v1.0" in text
    if suffix == ".json":
        assert json.loads(text)["scenarios"][0]["expert_score"] == 0.97


def test_mine_inter_keeps_what_the_expert_solves_and_cav_does_not(tmp_path):
    # the expert cruises 1 s, then brakes for a standing car; CAV (zero acceleration now) runs into it
    logs = {
        "late_brake": lambda sid: stopped_car_log(sid, brake_at_s=1.0, car_x=88.8),
        "free": free_road_log,
    }
    mined = mine_inter(
        [("late_brake", 0), ("free", 0)],
        "v1.0",
        log_factory=lambda spec: logs[spec.scenario_type](f"{spec.scenario_type}/{spec.seed}"),
        out_path=tmp_path / "inter.json",
    )
    assert mined == [("late_brake", 0)]
    assert read_mined(tmp_path / "inter.json") == mined


def test_constant_acceleration_planner_stops_at_standstill():
    speeds = constant_acceleration_speeds(4.0, -2.0, 40, 0.1, 40.0)
    assert speeds[0] == 4.0 and speeds[20] == pytest.approx(0.0) and (speeds[20:] == 0.0).all()
    assert constant_acceleration_speeds(10.0, 1.0, 10, 0.1, 40.0)[-1] == pytest.approx(11.0)
    log = stopped_car_log()
    scene = log.scene_at(0)
    planner = build_planner("constant_acceleration")
    assert isinstance(planner, ConstantAccelerationPlanner)
    traj = planner.compute_planner_trajectory(PlannerInput(0, scene))
    traj.validate()
    expected = constant_acceleration_speeds(float(scene.ego_state[EgoIndex.VX]), float(scene.ego_state[EgoIndex.AX]), 80, 0.1, 40.0)
    np.testing.assert_allclose(traj.states[1:-1, EgoIndex.VX], expected[1:-1], atol=1e-6)
