"""scripts/device_train.sh (the bounded GPU run) works end to end: its CPU dry run builds both caches,
trains from the shipped model's weights, and copies back a checkpoint that loads, with its card."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")

from betop_planner.model.build import betop_model_factory  # noqa: E402
from betop_planner.model.checkpoint import load_checkpoint  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_device_script_dry_run(tmp_path):
    out = tmp_path / "out"
    env = {
        **os.environ,
        "DRY_RUN": "1",
        "PYTHON": sys.executable,
        "WORK": str(tmp_path / "work"),
        "OUT": str(out),
        "OMP_NUM_THREADS": "1",
        "DRY_SCENARIOS": "cut_in:0",
    }
    done = subprocess.run(["bash", str(ROOT / "scripts" / "device_train.sh")], env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    assert sorted(p.name for p in out.iterdir()) == ["best.md", "best.pt", "metrics.csv", "run.txt"]
    run = (out / "run.txt").read_text()
    assert "steps=2" in run and "accelerator=cpu" in run
    loaded = load_checkpoint(out / "best.pt", betop_model_factory)
    assert loaded.model_config["d_model"] == 64
    assert loaded.training["init_from"].endswith("betop_synthetic_small_0_6.pt")
