"""A nuPlan simulation that needs nuPlan's data and lacks it stops with one line (no devkit needed here).

Our Hydra search-path plugin runs before the devkit composes its config; it asks
``betop_planner.common.nuplan_env.nuplan_data_problem`` whether to stop. That decision is tested
here as the pure function it is; the plugin's real run is checked against an installed devkit.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import pytest
import yaml

from betop_planner.common.nuplan_env import (
    DATA_FREE_BUILDERS,
    DEVKIT_DEFAULTS,
    nuplan_data_problem,
    scenario_builders,
)

REPO = Path(__file__).resolve().parent.parent
SCRIPT = "/opt/nuplan-devkit/nuplan/planning/script/run_simulation.py"
README_RUN = [SCRIPT, "+betop_benchmark=cls_nr_test14_hard", "planner=betop", "worker=sequential"]
# what the plugin sees without any set-up: run_simulation.py has set its two defaults at import
BARE_ENV = {name: os.path.expanduser(value) for name, value in DEVKIT_DEFAULTS.items()}
DATA_ENV = {"NUPLAN_DATA_ROOT": "/data/nuplan", "NUPLAN_MAPS_ROOT": "/data/nuplan/maps", "NUPLAN_EXP_ROOT": "/exp"}


def _no_folders(path: str) -> bool:
    return False


def _folders(path: str) -> bool:
    return path.startswith("/data")


def test_the_readme_command_without_the_data_gets_one_line_naming_what_is_missing_and_the_docs():
    line = nuplan_data_problem(README_RUN, BARE_ENV, _no_folders)
    assert line is not None and "\n" not in line
    assert "NUPLAN_MAPS_ROOT is not set" in line
    assert f"NUPLAN_DATA_ROOT={BARE_ENV['NUPLAN_DATA_ROOT']} (the devkit's default) is not a folder" in line
    assert "NUPLAN_EXP_ROOT" in line and "docs/nuplan.md" in line and "scenario_builder=betop_synthetic" in line
    # a maps variable that names no folder is named too
    line = nuplan_data_problem(README_RUN, {**DATA_ENV, "NUPLAN_MAPS_ROOT": "/nowhere"}, _folders)
    assert "NUPLAN_MAPS_ROOT=/nowhere is not a folder" in line and "NUPLAN_DATA_ROOT" not in line.split(":")[0]


def test_the_readme_command_with_the_data_goes_on():
    assert nuplan_data_problem(README_RUN, DATA_ENV, _folders) is None
    # the builder's own fields set on the command line stand in for the variables
    roots = ["scenario_builder.data_root=/d", "scenario_builder.map_root=/m"]
    assert nuplan_data_problem(README_RUN + roots, BARE_ENV, _no_folders) is None
    assert "NUPLAN_MAPS_ROOT" in nuplan_data_problem(README_RUN + roots[:1], BARE_ENV, _no_folders)


@pytest.mark.parametrize(
    "extra",
    [
        ["scenario_builder=betop_synthetic"],
        ["scenario_builder='betop_synthetic'"],
        ["+scenario_builder=betop_synthetic"],
        ["scenario_builder=nuplan_mini", "scenario_builder=betop_synthetic"],  # the last one wins, as in Hydra
    ],
)
def test_our_synthetic_builder_runs_without_any_data(extra):
    assert nuplan_data_problem(README_RUN + extra, BARE_ENV, _no_folders) is None
    assert nuplan_data_problem([SCRIPT, "+simulation=closed_loop_nonreactive_agents"] + extra, {}, _no_folders) is None


@pytest.mark.parametrize(
    "argv",
    [
        README_RUN + ["scenario_builder=betop_synthetic,nuplan_mini", "-m"],  # a sweep with one nuPlan builder
        README_RUN + ["scenario_builder=betop_synthetic", "scenario_builder=nuplan"],
        [SCRIPT, "+simulation=closed_loop_nonreactive_agents", "planner=betop"],  # the devkit's default builder
    ],
)
def test_any_nuplan_builder_needs_the_data(argv):
    assert nuplan_data_problem(argv, BARE_ENV, _no_folders) is not None


@pytest.mark.parametrize(
    "argv",
    [
        ["/opt/nuplan-devkit/nuplan/planning/script/run_nuboard.py", "simulation_path=/x"],  # not a simulation
        ["/usr/bin/pytest", "tests"],  # compose() inside a test or a tool: its overrides are not on sys.argv
        README_RUN + ["--cfg", "job"],
        README_RUN + ["--help"],
        README_RUN + ["--info=searchpath"],
        [],
    ],
)
def test_commands_that_read_no_scenario_are_never_stopped(argv):
    assert nuplan_data_problem(argv, {}, _no_folders) is None


def test_the_builder_is_read_as_hydra_reads_the_command_line():
    assert scenario_builders(["planner=betop"]) == ("nuplan_mini",)
    assert scenario_builders(["scenario_builder=a,b", "--config-name=x"]) == ("a", "b")
    assert scenario_builders(["scenario_builder.scenarios='cut_in:1'", "scenario_builder=c"]) == ("c",)


def test_the_data_free_builders_are_exactly_ours_and_read_no_nuplan_variable():
    folder = REPO / "config" / "nuplan" / "scenario_builder"
    ours = sorted(p.stem for p in folder.glob("*.yaml"))
    assert ours == sorted(DATA_FREE_BUILDERS)
    for name in ours:
        text = (folder / f"{name}.yaml").read_text(encoding="utf-8")
        assert "NUPLAN_" not in re.sub(r"#.*", "", text), name  # no ${oc.env:NUPLAN_...} to resolve
        assert yaml.safe_load(text)["_target_"].startswith("betop_planner.")


def test_the_plugin_stops_on_the_decision_before_adding_our_configs():
    source = (REPO / "betop_planner" / "nuplan" / "plugin" / "hydra_plugin.py").read_text(encoding="utf-8")
    body = source.split("def manipulate_search_path", 1)[1]
    assert body.index("nuplan_data_problem(sys.argv, os.environ)") < body.index("raise SystemExit(EXIT_USAGE)")
    assert body.index("raise SystemExit(EXIT_USAGE)") < body.index("search_path.append(")
    assert "EXIT_USAGE = 2" in source and "print(problem, file=sys.stderr)" in body


@pytest.mark.parametrize("doc, section", [("README.md", "## Running it in nuPlan"), ("docs/nuplan.md", "")])
def test_the_docs_name_the_variables_a_nuplan_run_needs(doc, section):
    text = (REPO / doc).read_text(encoding="utf-8")
    if section:
        text = text.split(section, 1)[1].split("\n## ", 1)[0]
    for variable in ("NUPLAN_DATA_ROOT", "NUPLAN_MAPS_ROOT", "NUPLAN_EXP_ROOT"):
        assert variable in text, (doc, variable)
