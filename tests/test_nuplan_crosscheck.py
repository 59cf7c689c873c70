"""benchmarks/nuplan_crosscheck.py: our metrics vs nuPlan's metric engine, rerunnable by anyone.

Skips (with the reason) when the nuPlan devkit is not importable.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("nuplan", reason="nuPlan devkit not installed (see docs/nuplan.md); the cross-check needs it")
pytest.importorskip("geopandas", reason="nuPlan devkit runtime dependencies missing (see docs/nuplan.md)")

pytestmark = pytest.mark.nuplan

REPO_ROOT = Path(__file__).resolve().parents[1]
SCRIPT = REPO_ROOT / "benchmarks" / "nuplan_crosscheck.py"


def _crosscheck(*args: str) -> subprocess.CompletedProcess:
    """:param args: script arguments. :return: the finished run (as installed: no PYTHONPATH)."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True, timeout=600, env=env)


@pytest.mark.slow
def test_pdm_closed_turn_agrees_on_every_sub_metric(tmp_path) -> None:
    """A left turn whose first simulated step turns the wheels from straight: nuPlan's comfort
    reads the initial state's yaw acceleration, ours the same backward difference, and every
    sub-metric agrees at 1e-6 (the comfort value used to differ on identical ego paths)."""
    proc = _crosscheck(
        "--planners",
        "pdm_closed",
        "--scenarios",
        "t_junction_left_turn:31000",
        "--challenges",
        "closed_loop_nonreactive_agents",
        "--json",
        str(tmp_path / "rows.json"),
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "| pdm_closed | cls_nr | 8 | 8 | 0 |" in proc.stdout, proc.stdout[-2000:]
    assert "every sub-metric value agrees" in proc.stdout
    import json

    rows = json.loads((tmp_path / "rows.json").read_text())
    assert rows[0]["max_ego_dev_m"] < 1e-6 and rows[0]["nuplan"]["ego_is_comfortable"] == rows[0]["ours"]["ego_is_comfortable"]


def test_crosscheck_rejects_unknown_names_clearly() -> None:
    """Unknown planners, challenges and scenario types fail in one line naming the known ones."""
    for args, needle in (
        (["--planners", "nope"], "unknown planner 'nope'"),
        (["--challenges", "open_loop"], "unknown challenge 'open_loop'"),
        (["--scenarios", "roundabout:1"], "unknown scenario type 'roundabout'"),
    ):
        proc = _crosscheck(*args)
        assert proc.returncode != 0 and needle in proc.stderr, (args, proc.stderr[-500:])


@pytest.mark.slow
def test_interactive_agents_agree_inside_nuplan(tmp_path) -> None:
    """The interactive closed loop in nuPlan's simulator (``observation=betop_interactive_agents``)
    drives the same actors as the core's ``cls_i``: IDM deviates from the expert at a left turn,
    the actors react, and every sub-metric agrees at 1e-6."""
    proc = _crosscheck(
        "--planners",
        "idm",
        "--scenarios",
        "unprotected_left_turn:10001",
        "--challenges",
        "closed_loop_interactive_agents",
        "--json",
        str(tmp_path / "rows.json"),
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "| idm | cls_i | 8 | 8 | 0 |" in proc.stdout, proc.stdout[-2000:]
    import json

    row = json.loads((tmp_path / "rows.json").read_text())[0]
    # the reacting actors make this run lose its time-to-collision bound; with the log's actors (cls_nr) it holds
    assert row["nuplan"]["time_to_collision_within_bound"] == row["ours"]["time_to_collision_within_bound"] == 0.0
