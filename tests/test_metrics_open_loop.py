"""Open-loop metrics: perfect plans, plans displaced by known amounts, sampling and bad input."""

from __future__ import annotations

import numpy as np
import pytest
from metrics_fixtures import NUM_HISTORY_STEPS, NUM_ITERATIONS, constant_speed_ego, expert_plans, make_history, make_log, straight_map

from betop_planner.common.state import NUM_FUTURE_STEPS
from betop_planner.common.vehicle import PACIFICA
from betop_planner.history import Challenge
from betop_planner.metrics import MetricInputError, open_loop_metrics, score_history
from betop_planner.metrics.open_loop import open_loop_errors
from betop_planner.trajectory import Trajectory

H, I = NUM_HISTORY_STEPS, NUM_ITERATIONS
STEPS = np.arange(NUM_FUTURE_STEPS + 1)  # plan state index; 10 per second


@pytest.fixture(scope="module")
def log():
    return make_log(straight_map(), constant_speed_ego(10.0, 10.0, t0=H))


def _run(log, offset=None, trajectories=None):
    plans = trajectories if trajectories is not None else expert_plans(log, offset)
    return make_history(log, log.ego[H : H + I], challenge=Challenge.OPEN_LOOP, trajectories=plans)


def test_perfect_plan_scores_one(log):
    m = open_loop_metrics(_run(log))
    assert all(v == pytest.approx(1.0) for v in m.values())
    assert score_history(_run(log)) == m


def test_constant_lateral_offset(log):
    d = 1.0
    offset = np.zeros((NUM_FUTURE_STEPS + 1, 2))
    offset[1:, 1] = d
    m = open_loop_metrics(_run(log, offset))
    assert m["planner_expert_average_l2_error_within_bound"] == pytest.approx(1 - d / 8)
    assert m["planner_expert_final_l2_error_within_bound"] == pytest.approx(1 - d / 8)
    assert m["planner_expert_average_heading_error_within_bound"] == pytest.approx(1.0)
    assert m["planner_miss_rate_within_bound"] == 1.0
    assert m["score"] == pytest.approx((2 * (1 - d / 8) + 4) / 6)


def test_growing_offset_errors_per_horizon(log):
    # the plan drifts sideways by 0.5 m per second: errors 0.5, 1.0, ..., 4.0 at the 1 Hz points
    offset = np.zeros((NUM_FUTURE_STEPS + 1, 2))
    offset[:, 1] = 0.05 * STEPS
    err = open_loop_errors(_run(log, offset))
    assert err["ade"].shape == (3, 15)  # horizons x frames 0, 10, ..., 140
    np.testing.assert_allclose(err["ade"][:, 0], [1.0, 1.5, 2.25])
    np.testing.assert_allclose(err["fde"][:, 0], [1.5, 2.5, 4.0])
    m = open_loop_metrics(_run(log, offset))
    assert m["planner_expert_average_l2_error_within_bound"] == pytest.approx(1 - np.mean([1.0, 1.5, 2.25]) / 8)
    assert m["planner_expert_final_l2_error_within_bound"] == pytest.approx(1 - np.mean([1.5, 2.5, 4.0]) / 8)
    assert m["planner_miss_rate_within_bound"] == 1.0


def test_large_offset_is_a_miss(log):
    offset = np.zeros((NUM_FUTURE_STEPS + 1, 2))
    offset[1:, 1] = 7.0  # beyond the 6 m miss threshold of the 3 s horizon
    m = open_loop_metrics(_run(log, offset))
    assert m["planner_miss_rate_within_bound"] == 0.0
    assert m["score"] == 0.0


def test_heading_error(log):
    plans = expert_plans(log)
    turned = []
    for p in plans:
        s = p.states.copy()
        s[1:, 2] += 0.4
        turned.append(Trajectory(s, p.start_time_s))
    m = open_loop_metrics(_run(log, trajectories=turned))
    # rotating the rear-axle heading also moves the box centre by 1.461 m * chord(0.4 rad)
    chord = 2 * PACIFICA.rear_axle_to_center * np.sin(0.2)
    assert m["planner_expert_average_heading_error_within_bound"] == pytest.approx(0.5)
    assert m["planner_expert_final_heading_error_within_bound"] == pytest.approx(0.5)
    assert m["planner_expert_average_l2_error_within_bound"] == pytest.approx(1 - chord / 8)


def test_open_loop_without_plans_raises(log):
    with pytest.raises(MetricInputError, match="trajectories"):
        open_loop_metrics(_run(log, trajectories=[]))


def test_short_plan_raises(log):
    short = [Trajectory(p.states[:40], p.start_time_s) for p in expert_plans(log)]
    with pytest.raises(MetricInputError, match="covers"):
        open_loop_metrics(_run(log, trajectories=short))
