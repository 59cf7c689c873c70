"""The package as installed, seen by nuPlan's scripts, and the documented nuPlan commands.

- Hydra discovers plugins by listing the ``hydra_plugins`` namespace (pkgutil): checked in a fresh
  interpreter, outside the repository and without ``PYTHONPATH``, so that only the installation
  (editable or not) can make it work;
- every documented ``run_simulation.py`` command writes to a folder that names its challenge (nuPlan's
  metric aggregator reads only such metric files; elsewhere a run ends with no final score);
- the pin set of docs/nuplan.md holds what the devkit imports at run time and what ``betop train`` needs.

The devkit-free checks run everywhere; the ones that compose nuPlan's configs skip without the devkit.
"""

from __future__ import annotations

import importlib.util
import json
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path
from typing import List, Tuple

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
HAS_NUPLAN = importlib.util.find_spec("nuplan") is not None
CHALLENGE_OF_PRESET = {"cls_nr": "closed_loop_nonreactive_agents", "cls_r": "closed_loop_reactive_agents", "ols": "open_loop_boxes"}
DOCS_WITH_COMMANDS = ["docs/nuplan.md", "docs/user_guide.md", "docs/nuplan_benchmarks.md", "docs/nuboard.md", "sim_configs/README.md", "README.md"]


def _clean_env() -> dict:
    """:return: this environment without PYTHONPATH (the installation alone must find the package)."""
    return {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}


def _run_clean(code: str, cwd: Path, timeout: int = 300) -> subprocess.CompletedProcess:
    """:param code: Python source. :param cwd: a folder outside the repository. :return: the finished process."""
    return subprocess.run([sys.executable, "-c", code], cwd=cwd, env=_clean_env(), capture_output=True, text=True, timeout=timeout)


def _require_installed(tmp_path: Path) -> None:
    """Skip when betop_planner is importable only from the repository root (not installed)."""
    proc = _run_clean("import betop_planner", tmp_path)
    if proc.returncode != 0:
        pytest.skip("betop_planner is not installed in this interpreter (pip install -e .); nothing to check")


def test_hydra_lists_our_plugin_in_a_clean_subprocess(tmp_path) -> None:
    """pkgutil, the way Hydra scans plugins, sees hydra_plugins.betop_planner_searchpath as installed.

    setuptools' default editable install maps packages through an import hook that pkgutil cannot
    list; the package declares its root directory so that the editable install is a plain path."""
    _require_installed(tmp_path)
    code = "import json, pkgutil, hydra_plugins; print(json.dumps([m.name for m in pkgutil.iter_modules(hydra_plugins.__path__)]))"
    proc = _run_clean(code, tmp_path)
    assert proc.returncode == 0, proc.stderr[-2000:]
    names = json.loads(proc.stdout.strip().splitlines()[-1])
    assert "betop_planner_searchpath" in names, f"Hydra cannot list the plugin (hydra_plugins path entries: {names}); reinstall with pip install -e ."


@pytest.mark.nuplan
@pytest.mark.slow
def test_nuplan_config_finds_our_groups_in_a_clean_subprocess(tmp_path) -> None:
    """nuPlan's simulation config composes planner=betop_core_idm, the synthetic builder and a
    benchmark preset with no PYTHONPATH and no search-path override, as run_simulation.py would."""
    if not HAS_NUPLAN:
        pytest.skip("nuPlan devkit not installed (see docs/nuplan.md)")
    _require_installed(tmp_path)
    code = """
import json
from hydra.core.plugins import Plugins
from hydra.plugins.search_path_plugin import SearchPathPlugin
from betop_planner.nuplan.plugin.simulation_setup import compose_simulation_config
plugins = [p.__name__ for p in Plugins.instance().discover(SearchPathPlugin)]
cfg = compose_simulation_config(["+betop_benchmark=cls_nr_test14_hard", "planner=betop_core_idm",
                                 "scenario_builder=betop_synthetic", "scenario_filter=betop_synthetic_one_per_type"])
print(json.dumps({"plugins": plugins, "planner": cfg.planner.betop_core_idm._target_,
                  "builder": cfg.scenario_builder._target_, "job": cfg.job_name}))
"""
    proc = _run_clean(code, tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert "BetopPlannerSearchPathPlugin" in out["plugins"]
    assert out["planner"] == "betop_planner.nuplan.plugin.planners.CorePlannerAdapter"
    assert out["builder"].startswith("betop_planner.nuplan.world.scenario_builder")
    assert out["job"] == "closed_loop_nonreactive_agents"


# ------------------------------------------------------------------------------ documented commands
def _commands(text: str) -> List[str]:
    """:param text: a document. :return: its run_simulation.py commands, continuation lines joined."""
    joined = re.sub(r"\\\n\s*", " ", text)
    return [line.strip() for line in joined.splitlines() if "run_simulation.py" in line and "python" in line]


def _challenge_and_output(command: str) -> Tuple[str, str]:
    """:param command: a run_simulation.py command. :return: (its challenge, its output_dir or '')."""
    words = shlex.split(command.split("#")[0], posix=True)
    challenge = output = ""
    for w in words:
        if w.startswith("+betop_benchmark="):
            challenge = CHALLENGE_OF_PRESET[w.split("=", 1)[1].split("_test14")[0]]
        elif w.startswith("+simulation="):
            challenge = w.split("=", 1)[1]
        elif w.startswith("output_dir="):
            output = w.split("=", 1)[1]
    return challenge, output


def test_documented_commands_write_where_the_aggregator_looks() -> None:
    """Every run_simulation.py command with an output_dir names its challenge in that folder."""
    checked = 0
    for doc in DOCS_WITH_COMMANDS:
        for command in _commands((REPO_ROOT / doc).read_text(encoding="utf-8")):
            challenge, output = _challenge_and_output(command)
            assert challenge, f"{doc}: no challenge in {command}"
            if output:  # nuPlan's default output_dir already ends in the challenge's job name
                assert challenge in output, f"{doc}: output_dir {output} does not name {challenge}"
                checked += 1
    assert checked >= 20  # the preset table alone has 18


@pytest.mark.parametrize(
    "preset,challenge",
    [
        ("cls_nr_test14_hard", "closed_loop_nonreactive_agents"),
        ("cls_r_test14_random", "closed_loop_reactive_agents"),
        ("ols_test14_inter", "open_loop_boxes"),
    ],
)
def test_run_benchmark_script_names_the_challenge(tmp_path, preset, challenge) -> None:
    """sim_configs/run_benchmark.sh hands run_simulation.py an output_dir that names the challenge."""
    script = tmp_path / "nuplan" / "planning" / "script" / "run_simulation.py"
    script.parent.mkdir(parents=True)
    script.write_text("import json, sys\nprint(json.dumps(sys.argv[1:]))\n")  # stands in for the devkit
    env = dict(
        os.environ,
        NUPLAN_DEVKIT_ROOT=str(tmp_path),
        BETOP_OUT=str(tmp_path / "out"),
        PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}",
    )
    env.pop("BETOP_CKPT", None)
    proc = subprocess.run(
        ["bash", str(REPO_ROOT / "sim_configs" / "run_benchmark.sh"), preset, "betop"], env=env, capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 0, proc.stderr
    args = json.loads(proc.stdout)
    assert f"+betop_benchmark={preset}" in args
    assert f"output_dir={tmp_path / 'out'}/betop/{preset}/{challenge}" in args


def test_pin_set_has_what_the_devkit_imports_and_betop_train_needs() -> None:
    """The one pin list (requirements/nuplan.txt, installed by docs/nuplan.md and the Dockerfile)
    pins pytest (imported by the devkit at run time), ray, and lightning 2.x for betop train."""
    text = (REPO_ROOT / "requirements" / "nuplan.txt").read_text(encoding="utf-8")
    pins = dict(re.findall(r"^([A-Za-z][\w.-]*)==([\w.]+)", text, flags=re.M))
    assert "pytest" in pins
    assert pins.get("lightning", "").startswith("2.")
    assert pins.get("pytorch-lightning", "2").startswith("2.")
    assert pins.get("ray")


@pytest.mark.nuplan
@pytest.mark.slow
def test_ray_worker_scores_like_sequential_and_loads_the_model_once_per_process(tmp_path) -> None:
    """run_simulation.py planner=betop with worker=ray_distributed (local Ray, 2 processes) gives the
    sequential worker's scores, and no worker process loads the checkpoint more than once."""
    if not HAS_NUPLAN or importlib.util.find_spec("ray") is None:
        pytest.skip("nuPlan devkit or ray not installed (see docs/nuplan.md)")
    _require_installed(tmp_path)
    import nuplan.planning.script.run_simulation as run_simulation
    import pandas as pd

    env = dict(_clean_env(), NUPLAN_SIMULATION_ALLOW_ANY_BUILDER="1")
    results = {}
    for worker in (["worker=sequential"], ["worker=ray_distributed", "worker.threads_per_node=2"]):
        out = tmp_path / worker[0].split("=")[1] / "closed_loop_nonreactive_agents"
        cmd = [
            sys.executable,
            run_simulation.__file__,
            "+simulation=closed_loop_nonreactive_agents",
            "planner=betop",
            "scenario_builder=betop_synthetic",
            "scenario_filter=betop_synthetic_all",
            "scenario_builder.scenarios='cut_in:10000-10001,stop_and_go:10000'",
            *worker,
            f"output_dir={out}",
        ]
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=900, env=env, cwd=tmp_path)
        assert proc.returncode == 0, proc.stderr[-3000:]
        table = pd.read_parquet(next((out / "aggregator_metric").glob("*.parquet")))
        runs = pd.read_parquet(out / "runner_report.parquet")
        assert runs["succeeded"].all()
        assert (runs["process_model_loads"] == 1.0).all(), runs[["scenario_name", "process_id", "process_model_loads"]]
        results[worker[0]] = dict(zip(table["scenario"], table["score"]))
    seq, ray = results["worker=sequential"], results["worker=ray_distributed"]
    assert set(seq) == set(ray) and "final_score" in seq
    for key in seq:
        assert ray[key] == pytest.approx(seq[key], abs=1e-9), key


@pytest.mark.slow
def test_wheel_ships_the_plugin_and_the_nuplan_configs(tmp_path) -> None:
    """A non-editable install gets hydra_plugins/betop_planner_searchpath and every nuPlan config
    group (built as pip builds it, without network: no build isolation)."""
    import zipfile

    if importlib.util.find_spec("setuptools") is None:
        pytest.skip("setuptools not installed: cannot build the wheel without network")
    if importlib.util.find_spec("wheel") is None and importlib.util.find_spec("setuptools.command.bdist_wheel") is None:
        pytest.skip("neither wheel nor a setuptools with bdist_wheel: cannot build the wheel without network")
    proc = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", str(REPO_ROOT), "-w", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    names = zipfile.ZipFile(next(tmp_path.glob("*.whl"))).namelist()
    assert "hydra_plugins/betop_planner_searchpath/betop_planner_searchpath.py" in names
    assert not any(n.startswith("hydra_plugins/__init__") for n in names)  # a namespace, shared with other plugins
    # config/nuplan/ and the presets of sim_configs/ install as betop_planner/config/nuplan/
    configs = [
        ("betop_planner/", REPO_ROOT, REPO_ROOT / "config" / "nuplan"),
        ("betop_planner/config/nuplan/", REPO_ROOT / "sim_configs", REPO_ROOT / "sim_configs"),
    ]
    shipped = sorted(prefix + p.relative_to(base).as_posix() for prefix, base, folder in configs for p in folder.rglob("*.yaml"))
    assert shipped and set(shipped) <= set(names)
