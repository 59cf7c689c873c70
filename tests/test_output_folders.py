"""One owner per output folder, strict true / false options, capped workers, scenario-list messages, default folders."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import sim_fixtures as sf

from betop_planner.app.cli import RUNTIME_KEYS, main, strict_bool
from betop_planner.app.compose import ConfigError, compose
from betop_planner.common.resources import available_memory_bytes, cap_workers
from betop_planner.history import Challenge
from betop_planner.sim.results_store import OWNER_FILE, FolderBusyError, FolderOwnedError, ResultsStore
from betop_planner.sim.runner import SimulationRun, run_scenarios

ONE = "scenarios=cut_in:10000"
ROW = "cut_in__10000.json"
SPECS = [("cruise", 0), ("cruise", 1)]


def _error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err  # one line, no traceback
    return err[0]


def _run(out_dir, specs=SPECS, **kwargs):
    return run_scenarios(
        specs,
        SimulationRun(
            sf.make_planner,
            Challenge.CLOSED_LOOP_NONREACTIVE,
            out_dir,
            log_factory=sf.log_from_spec,
            score_fn=sf.score,
            controller_factory=sf.make_controller,
            progress=False,
            **kwargs,
        ),
    )


# ------------------------------------------------------------------ one owner per folder
HOLD_LOCK = textwrap.dedent(
    """
    import sys, time
    from betop_planner.sim.results_store import folder_lock

    with folder_lock(sys.argv[1], "planner=other challenge=cls_r"):
        print("locked", flush=True)
        time.sleep(120)
    """
)


def test_a_folder_another_live_run_writes_is_refused_and_its_lock_is_stale_once_that_run_died(tmp_path):
    holder = subprocess.Popen([sys.executable, "-c", HOLD_LOCK, str(tmp_path)], stdout=subprocess.PIPE)
    try:
        assert holder.stdout.readline().strip() == b"locked"
        with pytest.raises(FolderBusyError, match=rf"another run \(pid {holder.pid}: planner=other challenge=cls_r\)"):
            _run(tmp_path)
        assert not list(tmp_path.glob("*.json"))  # refused before any scenario
    finally:
        holder.kill()
        holder.wait()
    rows = _run(tmp_path)  # the lock file still names the dead pid: stale, taken
    assert [r["status"] for r in rows] == ["ok", "ok"]


def test_overwrite_replaces_another_configurations_rows(tmp_path):
    _run(tmp_path, specs=SPECS + [("cruise", 2)], run_config={"checkpoint": "v1"})
    _run(tmp_path, run_config={"checkpoint": "v2"}, overwrite=True)
    store = ResultsStore(tmp_path)
    assert not store.path("cruise/0002").exists()  # the old configuration's rows are gone, not mixed in
    assert json.loads((tmp_path / OWNER_FILE).read_text())["config"]["run_config"] == {"checkpoint": "v2"}
    _run(tmp_path, run_config={"checkpoint": "v2"})  # and the folder is the new configuration's


def test_a_folder_of_rows_without_an_owner_file_is_refused_for_another_configuration(tmp_path):
    _run(tmp_path, run_config={"checkpoint": "v1"})
    (tmp_path / OWNER_FILE).unlink()  # as an older version left it
    with pytest.raises(FolderOwnedError, match="written without an owner file: cruise__0000.json has config hash"):
        _run(tmp_path, run_config={"checkpoint": "v2"})
    _run(tmp_path, run_config={"checkpoint": "v1"})  # its own configuration resumes


def test_the_command_refuses_another_planners_folder_in_one_line_and_overwrite_replaces_it(tmp_path, capsys):
    out = tmp_path / "out"
    args = [ONE, "workers=1", f"output_dir={out}"]
    assert main(["simulate", "planner=constant_velocity"] + args) == 0
    capsys.readouterr()
    before = (out / ROW).read_text()
    assert main(["simulate", "planner=idm"] + args) == 2
    line = _error_line(capsys)
    assert "holds rows of another configuration (planner=constant_velocity" in line and "this run: planner=idm" in line
    assert "planner.name ('idm' here, 'constant_velocity' there)" in line and "overwrite=true" in line, line
    assert (out / ROW).read_text() == before
    assert main(["simulate", "planner=idm", "overwrite=true"] + args) == 0
    assert json.loads((out / ROW).read_text())["planner"] == "idm"
    assert main(["simulate", "planner=idm"] + args) == 0  # the folder is idm's now


def test_overwrite_stays_out_of_the_row_hash():
    assert "overwrite" in RUNTIME_KEYS
    assert compose("simulate", [])["overwrite"] is False and compose("pdm_score", [])["overwrite"] is False


# ------------------------------------------------------------------ default folders
def test_a_scenario_lists_default_folder_is_named_after_the_list_and_a_suites_after_the_suite():
    suite_run = compose("simulate", ["planner=idm", "suite=mini"])
    assert suite_run.output_dir == "results/idm/closed_loop_nonreactive_agents/mini"
    one, two = (compose("simulate", ["planner=idm", f"scenarios='{s}'"]).output_dir for s in ("cut_in:1", "cut_in:1,cut_in:2"))
    assert one.startswith("results/idm/closed_loop_nonreactive_agents/custom_") and len(Path(one).name) == len("custom_") + 8
    assert one != two
    assert compose("simulate", ["planner=idm", "scenarios='cut_in:1'"]).output_dir == one  # the same list, the same folder
    pdm = compose("pdm_score", ["planner=idm", "scenarios='cut_in:1'"]).output_dir
    assert pdm.startswith("results/idm/pdm_score_v1.0/custom_")
    assert compose("pdm_score", ["planner=idm"]).output_dir == "results/idm/pdm_score_v1.0/test"


# ------------------------------------------------------------------ strict true / false
@pytest.mark.parametrize("value, expected", [(True, True), (False, False), ("yes", True), ("no", False), ("False", False), (" TRUE ", True)])
def test_strict_bool_reads_the_four_words(value, expected):
    assert strict_bool(value, "resume") is expected


@pytest.mark.parametrize("value", [0, 1, 1.0, None, "maybe", "", "on"])
def test_strict_bool_refuses_anything_else(value):
    with pytest.raises(ConfigError, match="resume must be true or false"):
        strict_bool(value, "resume")


@pytest.mark.parametrize("override", ["resume=maybe", "resume=0", "resume=1", "resume=null", "overwrite=2"])
def test_the_command_refuses_a_non_boolean_in_one_line(tmp_path, capsys, override):
    out = tmp_path / "out"
    assert main(["simulate", "planner=constant_velocity", ONE, "workers=1", f"output_dir={out}", override]) == 2
    key = override.split("=")[0]
    assert f"{key} must be true or false" in _error_line(capsys)
    assert not out.exists()


def test_resume_no_recomputes_and_resume_yes_reads_back(tmp_path, capsys):
    out = tmp_path / "out"
    args = ["simulate", "planner=constant_velocity", ONE, "workers=1", f"output_dir={out}"]
    assert main(args) == 0
    written = (out / ROW).stat().st_mtime_ns
    assert main(args + ["resume=yes"]) == 0
    assert (out / ROW).stat().st_mtime_ns == written
    assert main(args + ["resume=no"]) == 0  # bool("no") is true: this used to resume
    assert (out / ROW).stat().st_mtime_ns != written


# ------------------------------------------------------------------ workers
def test_workers_are_capped_by_cores_and_memory(tmp_path):
    expected = "workers=999 capped to 2 (2 usable cores, memory for 34 workers at ~300 MB each)"
    assert cap_workers(999, cores=2, memory_bytes=10 * 2**30) == (2, expected)
    assert cap_workers(8, cores=16, memory_bytes=2**30)[0] == 3  # 1 GiB / 300 MB
    assert cap_workers(8, cores=16, memory_bytes=0)[0] == 1  # never below one
    assert cap_workers(2, cores=16, memory_bytes=2**40) == (2, None)
    meminfo = tmp_path / "meminfo"
    meminfo.write_text("MemTotal:       32000000 kB\nMemAvailable:    3072000 kB\n")
    assert available_memory_bytes(meminfo) == 3072000 * 1024
    assert available_memory_bytes(tmp_path / "missing") is None
    assert cap_workers(999, cores=4, meminfo=tmp_path / "missing") == (4, "workers=999 capped to 4 (4 usable cores)")


def test_the_command_notes_a_capped_worker_count(tmp_path, capsys):
    out = tmp_path / "out"
    args = ["simulate", "planner=constant_velocity", ONE, f"output_dir={out}"]
    assert main(args + ["workers=1"]) == 0
    capsys.readouterr()
    assert main(args + ["workers=999"]) == 0  # every row is read back: no pool is started
    printed = capsys.readouterr().out
    assert f"note: workers=999 capped to {min(len(os.sched_getaffinity(0)), 999)}" in printed
    assert "workers=999 ->" not in printed


# ------------------------------------------------------------------ scenario lists and result files
def test_a_list_of_separators_fails_in_one_line_before_any_folder(tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["simulate", "planner=constant_velocity", "scenarios=,,,", f"output_dir={out}"]) == 2
    assert "scenario list ',,,' names no scenarios" in _error_line(capsys)
    assert not out.exists()


def test_a_repeated_scenario_runs_once_with_a_note(tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["simulate", "planner=constant_velocity", "scenarios=cut_in:10000,cut_in:10000-10000", "workers=1", f"output_dir={out}"]) == 0
    assert "note: scenarios names 1 scenarios more than once (cut_in:10000); each runs once" in capsys.readouterr().out
    with open(out / "scenario_metrics.csv") as f:
        assert [r["scenario"] for r in csv.DictReader(f)] == ["cut_in/10000"]


@pytest.mark.parametrize("name", ["scenario_metrics.csv", "metrics_summary.json"])
def test_a_result_file_taken_by_a_folder_fails_before_any_scenario(tmp_path, capsys, name):
    out = tmp_path / "out"
    (out / name).mkdir(parents=True)
    assert main(["simulate", "planner=constant_velocity", ONE, "workers=1", f"output_dir={out}"]) == 2
    line = _error_line(capsys)
    assert f"'{out / name}' as a folder" in line, line
    assert not (out / ROW).exists()
