"""The key-agent forecast diagnostic (benchmarks/forecast_key_agents.py) compares forecasts with the log."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from benchmark_modules import load_benchmark  # noqa: E402
from model_fixtures import TINY_MODEL  # noqa: E402

from betop_planner.common.state import AgentIndex  # noqa: E402
from betop_planner.features.spec import FeatureSpec  # noqa: E402
from betop_planner.model import BeTopNet, ModelConfig  # noqa: E402
from betop_planner.planners.betop.inference import BeTopInference  # noqa: E402
from betop_planner.scenarios import generate  # noqa: E402

torch.set_num_threads(1)
forecast = load_benchmark("forecast_key_agents")


@pytest.fixture(scope="module")
def rows_and_log():
    torch.manual_seed(0)
    log = generate("zipper_merge", 20064)
    inference = BeTopInference(BeTopNet(ModelConfig(**TINY_MODEL)), FeatureSpec(), "cpu", 1)
    return forecast.key_agent_rows(log, inference, [0, 20, 140], 40), log


def test_rows_cover_the_key_agents_with_the_log_as_reference(rows_and_log):
    rows, log = rows_and_log
    key = set(log.metadata["key_agent_ids"])
    assert rows and {r["agent"] for r in rows} <= key
    assert {r["iteration"] for r in rows} == {0, 20}, "an iteration without 4 s of log left is skipped"
    ids = list(log.agents.ids)
    for r in rows:
        assert r["min_ade"] <= r["top1_ade"] + 1e-9, "the best mode is never worse than the most probable"
        j, k0 = ids.index(r["agent"]), log.step_index(r["iteration"])
        states = log.agents.states[j, k0 : k0 + 41]
        speed = np.hypot(states[:, AgentIndex.VX], states[:, AgentIndex.VY])
        assert r["group"] == ("slows" if speed[-1] <= speed[0] - forecast.SLOW_DROP else "keeps")
        # constant velocity along the heading (a vehicle moving forwards), by hand
        heading = states[0, AgentIndex.HEADING]
        t = 0.1 * np.arange(1, 41)[:, None]
        cv = states[0, :2] + t * speed[0] * np.array([np.cos(heading), np.sin(heading)])
        error = np.linalg.norm(cv - states[1:, :2], axis=-1)
        assert r["cv_ade"] == pytest.approx(error.mean(), abs=1e-6) and r["cv_fde"] == pytest.approx(error[-1], abs=1e-6)
        assert not r["cv_slows"], "constant velocity never slows an agent down"
        assert 0.0 <= r["p_slows"] <= 1.0 + 1e-9 and (r["p_slows"] > 0.0) == r["min_slows"]


def test_summary_splits_by_what_the_agent_does(rows_and_log):
    rows, _ = rows_and_log
    fake = [
        dict(rows[0], group="slows", top1_ade=2.0, top1_fde=4.0, top1_slows=False),
        dict(rows[0], group="keeps", top1_ade=1.0, top1_fde=2.0, top1_slows=True),
    ]
    lines = forecast.summary(fake)
    assert lines[2].startswith("| slows | 1 | 2.00 / 4.00 |") and "| 0% |" in lines[2] and lines[2].count("|") == lines[0].count("|") == 10
    assert lines[4].startswith("| all | 2 | 1.50 / 3.00 |")


def test_bad_arguments_are_refused(capsys):
    with pytest.raises(SystemExit):
        forecast.main(["--scenarios", "zipper_merge:20064", "--iterations", "a,b"])
    assert "--iterations" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        forecast.main(["--scenarios", "zipper_merge:20064", "--horizon", "20"])
