"""The devkit's run_simulation.py, as a subprocess, runs ``planner=betop`` (the shipped checkpoint)
closed loop on a synthetic scenario and writes metrics and a runner report naming the planner.

Skips (with the reason) when the nuPlan devkit is not importable.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("nuplan", reason="nuPlan devkit not installed (see docs/nuplan.md); the run_simulation CLI test needs it")
pytest.importorskip("geopandas", reason="nuPlan devkit runtime dependencies missing (see docs/nuplan.md)")
pd = pytest.importorskip("pandas", reason="pandas (a devkit dependency) is needed to read the runner report")

from betop_planner.planners.betop.shipped import SHIPPED_CHECKPOINT  # noqa: E402

pytestmark = pytest.mark.nuplan

REPO_ROOT = Path(__file__).resolve().parents[1]
EXPERIMENT = "closed_loop_nonreactive_agents"
SCENARIO = "cut_in:10000"
RUNNER_REPORT = "runner_report.parquet"  # the devkit's default runner_report_file
SUBPROCESS_TIMEOUT_S = 600


@pytest.mark.slow
def test_run_simulation_cli_runs_betop_with_shipped_checkpoint(tmp_path) -> None:
    """planner=betop without a checkpoint override: exit 0, metric parquets, a runner report for 'betop'."""
    import nuplan.planning.script.run_simulation as run_simulation

    assert SHIPPED_CHECKPOINT.is_file(), f"shipped checkpoint missing: {SHIPPED_CHECKPOINT}"
    output_dir = tmp_path / EXPERIMENT
    env = dict(
        os.environ,
        NUPLAN_SIMULATION_ALLOW_ANY_BUILDER="1",
        PYTHONPATH=os.pathsep.join(p for p in [str(REPO_ROOT), os.environ.get("PYTHONPATH", "")] if p),
    )
    cmd = [
        sys.executable,
        run_simulation.__file__,
        f"+simulation={EXPERIMENT}",
        "planner=betop",
        "planner.betop.num_threads=1",
        "scenario_builder=betop_synthetic",
        "scenario_filter=betop_synthetic_all",
        f"scenario_builder.scenarios='{SCENARIO}'",
        "worker=sequential",
        f"output_dir={output_dir}",
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=SUBPROCESS_TIMEOUT_S, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]

    metric_files = sorted((output_dir / "metrics").glob("*.parquet"))
    assert metric_files, f"no metric files under {output_dir / 'metrics'}"
    assert all(f.stat().st_size > 0 for f in metric_files)

    report_path = output_dir / RUNNER_REPORT
    assert report_path.is_file(), f"no runner report at {report_path}; files: {sorted(p.name for p in output_dir.iterdir())}"
    report = pd.read_parquet(report_path)
    assert len(report) == 1, report
    row = report.iloc[0]
    assert row["planner_name"] == "betop"
    assert bool(row["succeeded"]), row.get("error_message")
    # the planner report's statistics are flattened into the row: the core BeTop planner ran every
    # step (a synthetic log has 150 iterations, i.e. 149 planner calls) without failing; its
    # imminent-collision net may brake (the shipped model of 0.6.0 does so 6 times here, as in
    # the core simulator), which is a decision, not a failure
    assert row["core_num_steps"] > 100
    assert row["core_num_exception_fallbacks"] == 0 and row["core_num_non_finite_output_fallbacks"] == 0
    assert row["core_num_fallbacks"] == row["core_num_imminent_collision_fallbacks"]
    assert math.isfinite(row["core_inference_mean_ms"]) and row["core_inference_mean_ms"] > 0
