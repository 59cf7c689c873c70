"""benchmarks/tuplan_pdmscore_crosscheck.py: our PDMScore sub-scores against tuplan_garage's ``PDMScorer``.

Skips (with the reason) when the nuPlan devkit or tuplan_garage is not importable.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any, Dict, Tuple

import pytest

pytest.importorskip("nuplan", reason="nuPlan devkit not installed (see docs/nuplan.md); the cross-check needs it")
pytest.importorskip("geopandas", reason="nuPlan devkit runtime dependencies missing (see docs/nuplan.md)")
pytest.importorskip("tuplan_garage", reason="tuplan_garage not installed (see docs/crosscheck.md)")

pytestmark = pytest.mark.nuplan

REPO_ROOT = Path(__file__).resolve().parents[1]
SCRIPT = REPO_ROOT / "benchmarks" / "tuplan_pdmscore_crosscheck.py"


def _run(tmp_path: Path, types: str) -> Tuple[subprocess.CompletedProcess, Dict[str, Any]]:
    """:param types: comma-separated scenario types. :return: the finished run and its JSON records."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    out = tmp_path / "records.json"
    args = ["--seed", "45000", "--types", types, "--planner", "pdm_closed", "--tuplan-commit", "test", "--json", str(out)]
    proc = subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True, timeout=300, env=env)
    return proc, (json.loads(out.read_text()) if out.is_file() else {})


def test_pdmscore_agrees_with_tuplan_scorer_on_collision_and_ttc(tmp_path) -> None:
    """An at-fault collision with TTC 0 (signalized_intersection) and a clean run (cut_in): every
    sub-score of both rows agrees at 1e-6, for v1.0 and v1.1, and the script exits 0."""
    proc, data = _run(tmp_path, "signalized_intersection,cut_in")
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "every sub-score agrees within 1e-06 over 4 scenario-versions" in proc.stdout
    collided = [r for r in data["records"] if r["scenario"].startswith("signalized_intersection")]
    assert all(r["ours"]["no_collision"] == r["tuplan"]["no_collision"] == 0.0 and r["tuplan"]["ttc"] == 0.0 for r in collided)


def test_pdm_closed_with_tuplans_rules_stays_on_tuplans_drivable_area(tmp_path) -> None:
    """0.12.0's PDM-Closed cut the left turn's corner onto the intersection fillet, drivable for
    nuPlan's metric and not for tuplan's scorer (lanes only), so DAC differed there. 0.13.0's
    PDM-Closed scores its proposals by tuplan's rule and stays inside the lanes: every sub-score
    agrees and the script exits 0 (the scorer's own rule difference: tests/test_pdm_tuplan_rules.py)."""
    proc, data = _run(tmp_path, "unprotected_left_turn")
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    for rec in data["records"]:
        assert rec["reference_ours"]["drivable_area"] == rec["reference_tuplan"]["drivable_area"] == 1.0
        assert all(v <= 1e-6 for v in rec["max_abs_diff"].values())
