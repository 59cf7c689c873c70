"""The oracle-choice diagnostic (benchmarks/oracle_plan_choice.py) takes the plan nearest the expert's future."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from benchmark_modules import load_benchmark  # noqa: E402
from model_fixtures import TINY_MODEL  # noqa: E402

from betop_planner.model import BeTopNet, ModelConfig  # noqa: E402
from betop_planner.planners.betop.config import BeTopPlannerConfig  # noqa: E402
from betop_planner.scenarios import generate  # noqa: E402
from betop_planner.scene import EgoIndex  # noqa: E402

torch.set_num_threads(1)
oracle = load_benchmark("oracle_plan_choice")


def _planner():
    torch.manual_seed(0)
    return oracle.OracleChoiceBeTop(BeTopPlannerConfig(), model=BeTopNet(ModelConfig(**TINY_MODEL)))


def test_the_plan_nearest_the_expert_future_is_driven():
    log = generate("cut_in", 201)
    planner = _planner()
    planner.initialize_with_log(log)
    iteration = 30
    scene = log.scene_at(iteration)
    expert = log.future_ego(iteration, 80)[:, [EgoIndex.X, EgoIndex.Y, EgoIndex.HEADING]]  # [80, 3]
    plans = np.stack([expert + [0.0, 3.0, 0.0], expert + [0.2, 0.1, 0.0], expert - [5.0, 0.0, 0.0]])  # [3, 80, 3]
    planner._plans = plans
    driven = planner._trajectory(scene, plans[0]).states[1:, [EgoIndex.X, EgoIndex.Y]]
    assert np.allclose(driven, plans[1][:, :2])  # the scorer's pick (plans[0]) is replaced by the nearest
    planner._plans = None  # no plans stashed (e.g. a fallback step): the given plan is kept
    assert np.allclose(planner._trajectory(scene, plans[0]).states[1:, [EgoIndex.X, EgoIndex.Y]], plans[0][:, :2])


def test_summary_reports_both_planners_per_type():
    results = {"betop": {"cut_in:1": 1.0, "stop_and_go:1": 0.0}, "oracle_choice": {"cut_in:1": 0.5, "stop_and_go:1": 1.0}}
    lines = oracle.summary(results)
    assert lines[2] == "| all | 2 | 0.500 | 0.750 |" and "| stop_and_go | 1 | 0.000 | 1.000 |" in lines
