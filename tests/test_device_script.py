"""scripts/device_train.sh (the bounded GPU run) works end to end: its CPU dry run builds both caches,
trains from the shipped model's weights (with route attention and a carried extra cache), and copies
back a checkpoint that loads, with its card; a bad variable fails before any cache is built."""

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
    extra = tmp_path / "extra"  # stands in for a recovery cache carried to the GPU machine
    built = subprocess.run(
        [sys.executable, "-m", "betop_planner.app.cli", "cache", "data.build.scenarios=stop_and_go:1", f"data.cache_dir={extra}"],
        env={**os.environ, "OMP_NUM_THREADS": "1"},
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert built.returncode == 0, built.stderr[-2000:]
    env = {
        **os.environ,
        "DRY_RUN": "1",
        "PYTHON": sys.executable,
        "WORK": str(tmp_path / "work"),
        "OUT": str(out),
        "OMP_NUM_THREADS": "1",
        "DRY_SCENARIOS": "cut_in:0",
        "ROUTE": "1",
        "EXTRA_CACHES": str(extra),
    }
    done = subprocess.run(["bash", str(ROOT / "scripts" / "device_train.sh")], env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    assert sorted(p.name for p in out.iterdir()) == ["best.md", "best.pt", "metrics.csv", "run.txt"]
    run = (out / "run.txt").read_text()
    assert "steps=2" in run and "accelerator=cpu" in run and "route=1" in run
    loaded = load_checkpoint(out / "best.pt", betop_model_factory)
    assert loaded.model_config["d_model"] == 64 and loaded.model_config["route_attention"]
    assert loaded.training["init_from"].endswith("betop_synthetic_small_0_6.pt")
    assert str(extra) in (out / "best.md").read_text()  # the card names the extra cache trained on


@pytest.mark.parametrize(("variable", "value", "message"), [("ROUTE", "yes", "ROUTE must be 0 or 1"), ("EXTRA_CACHES", "nowhere", "holds no cache")])
def test_device_script_refuses_a_bad_variable_before_building(tmp_path, variable, value, message):
    env = {**os.environ, "DRY_RUN": "1", "PYTHON": sys.executable, "WORK": str(tmp_path / "work"), "OUT": str(tmp_path / "out"), variable: value}
    done = subprocess.run(["bash", str(ROOT / "scripts" / "device_train.sh")], env=env, capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and message in done.stderr
    assert not (tmp_path / "work").exists()  # nothing was built
