"""The command fails loudly: bad overrides and unbuildable planners stop it before any scenario,
its exit status says whether every scenario ran, and resume trusts only intact result rows."""

from __future__ import annotations

import errno
import importlib.util
import json
import os
import shutil

import pytest
import sim_fixtures as sf

from betop_planner.app.cli import main
from betop_planner.history import Challenge
from betop_planner.planners.registry import register_planner
from betop_planner.sim.results_store import ROW_DIGEST_KEY, ResultsStore, ResultsStoreWarning
from betop_planner.sim.runner import SimulationRun, run_scenarios

ONE = "scenarios=cut_in:10000"


def _error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err  # one line, no traceback
    return err[0]


# the BeTop planners and the training commands need torch (the core on Python 3.9 runs without it)
needs_torch = pytest.mark.skipif(importlib.util.find_spec("torch") is None, reason="needs torch")


# ------------------------------------------------------------------ item 1: unbuildable planners
@pytest.mark.parametrize(
    "overrides, cause",
    [
        pytest.param(["planner.params.checkpoint={tmp}/missing.pt"], "missing.pt does not exist", marks=needs_torch),
        (["planner=idm", "+planner.params.x=1"], "no option(s) ['x']"),
        pytest.param(["planner.params.num_threads=0"], "'num_threads' must be a positive integer", marks=needs_torch),
        pytest.param(["planner.params.selection.scoring=nosuch"], "'scoring' must be one of", marks=needs_torch),
        pytest.param(["planner=betop_pdm", "planner.params.checkpoint={tmp}/random.pt"], "random.pt", marks=needs_torch),
    ],
)
def test_a_planner_that_cannot_be_built_stops_the_run_before_any_scenario(tmp_path, capsys, overrides, cause):
    (tmp_path / "random.pt").write_bytes(os.urandom(4096))
    out = tmp_path / "out"
    args = ["simulate", ONE, "workers=1", f"output_dir={out}"] + [o.format(tmp=tmp_path) for o in overrides]
    assert main(args) == 2
    line = _error_line(capsys)
    assert "cannot build planner" in line and cause in line, line
    assert not (out / "metrics_summary.json").exists() and not list(out.glob("*.json"))


@needs_torch
def test_pdm_score_with_an_unbuildable_planner_exits_nonzero(tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["pdm_score", "planner=betop", f"planner.params.checkpoint={tmp_path}/missing.pt", ONE, "workers=1", f"output_dir={out}"]) == 2
    assert "missing.pt does not exist" in _error_line(capsys)
    assert not list(out.glob("*.json"))


class _FailsMidRun(sf.SpeedPlanner):
    """Built fine, fails inside the simulation (the engine isolates it and brakes)."""

    def compute_planner_trajectory(self, current_input):
        raise RuntimeError("boom in step")


def test_exit_status_says_some_scenarios_failed(tmp_path, capsys):
    register_planner("_test_fails_mid_run", lambda **kw: _FailsMidRun(10.0), overwrite=True)
    out = tmp_path / "out"
    assert main(["simulate", "planner=constant_velocity", ONE, "workers=1", f"output_dir={out}"]) == 0
    code = main(["simulate", "planner=constant_velocity", "planner.name=_test_fails_mid_run", ONE, "workers=1", f"output_dir={tmp_path / 'failing'}"])
    assert code == 1
    assert "1 of 1 scenarios failed (planner_failure)" in capsys.readouterr().err
    assert (tmp_path / "failing" / "metrics_summary.json").exists()  # the run itself finished and is scored


# ------------------------------------------------------------------ item 7: readable CLI errors
@pytest.mark.parametrize(
    "override, expected",
    [
        ("planner=nosuch", "unknown planner 'nosuch'; choose one of ['betop', 'betop_network', 'betop_pdm'"),
        ("chalenge=cls_r", "unknown key 'chalenge' (did you mean 'challenge'?)"),
        ("+suit=mini", "unknown key '+suit' (did you mean 'suite'?)"),
        ("scenarios=cut_in:0-99999999999", "at most 100,000"),
        ("workers=1.5", "workers must be a positive integer, got 1.5"),
        ("workers=0", "workers must be a positive integer, got 0"),
        ("planner.params.lamda_m=1", "known keys under 'planner.params': []; a new key is added as '+planner.params.lamda_m=...'"),
    ],
)
def test_bad_overrides_give_one_line_with_the_choices(tmp_path, capsys, override, expected):
    args = ["simulate", "planner=constant_velocity", ONE, "workers=1", f"output_dir={tmp_path / 'out'}", override]
    assert main(args) == 2
    line = _error_line(capsys)
    assert expected in line, line
    assert not (tmp_path / "out").exists() or not list((tmp_path / "out").iterdir())


@needs_torch
def test_a_training_override_that_adds_an_unknown_node_is_refused(capsys):
    assert main(["cache", "+modl.d_model=64"]) == 2
    assert "unknown key '+modl' (did you mean 'model'?)" in _error_line(capsys)
    assert main(["cache", "data.build.worker=2"]) == 2
    assert "unknown key 'data.build.worker' (did you mean 'workers'?)" in _error_line(capsys)
    assert main(["cache", "data.build.workers=1.5"]) == 2
    assert "data.build.workers must be a positive integer" in _error_line(capsys)


def test_an_output_dir_that_cannot_be_written_fails_before_the_first_scenario(tmp_path, capsys, monkeypatch):
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    assert main(["simulate", "planner=constant_velocity", ONE, f"output_dir={blocker}"]) == 2
    assert "exists and is not a folder" in _error_line(capsys)

    import betop_planner.common.io as io

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(io, "atomic_write_text", full)
    assert main(["simulate", "planner=constant_velocity", ONE, f"output_dir={tmp_path / 'full'}"]) == 2
    assert "cannot be written: No space left on device" in _error_line(capsys)
    monkeypatch.undo()
    if os.geteuid() != 0:  # root writes into read-only folders
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o500)
        assert main(["simulate", "planner=constant_velocity", ONE, f"output_dir={ro}"]) == 2
        assert "cannot be written" in _error_line(capsys)


# ------------------------------------------------------------------ item 2: resume trusts only intact rows
SPECS = [("cruise", 0), ("cruise", 1)]


def _run(out_dir, log_factory=None):
    log_factory = log_factory or _Counting()  # the same factory kind every run: it is part of the config hash
    return run_scenarios(
        SPECS,
        SimulationRun(
            sf.make_planner,
            Challenge.CLOSED_LOOP_NONREACTIVE,
            out_dir,
            workers=1,
            log_factory=log_factory,
            score_fn=sf.score,
            controller_factory=sf.make_controller,
            progress=False,
        ),
    )


class _Counting:
    """Counts the logs it builds."""

    def __init__(self) -> None:
        self.built: list = []

    def __call__(self, spec):
        self.built.append(spec.scenario_id)
        return sf.log_from_spec(spec)


@pytest.mark.parametrize(
    "edit, reason",
    [
        (lambda row: row["metrics"].update(score=7.5), "does not match the content"),
        (lambda row: row.update(metrics={}), "does not match the content"),
        (lambda row: row.pop(ROW_DIGEST_KEY), "no 'row_sha256'"),
    ],
)
def test_an_edited_row_is_recomputed_with_a_warning_naming_its_file(tmp_path, edit, reason):
    first = _run(tmp_path)
    store = ResultsStore(tmp_path)
    path = store.path("cruise/0001")
    row = json.loads(path.read_text())
    edit(row)
    path.write_text(json.dumps(row))
    counting = _Counting()
    with pytest.warns(ResultsStoreWarning, match=f"cruise__0001.json.*{reason}"):
        again = _run(tmp_path, counting)
    assert counting.built == ["cruise/0001"]  # only the edited row
    assert again[1]["metrics"] == first[1]["metrics"]


@pytest.mark.parametrize(
    "field, value, reason", [("status", None, "status None"), ("metrics", {}, "with no metrics"), ("metrics", {"score": "high"}, "not numbers")]
)
def test_a_row_with_a_valid_digest_but_a_bad_schema_is_recomputed(tmp_path, field, value, reason):
    _run(tmp_path)
    store = ResultsStore(tmp_path)
    row = json.loads(store.path("cruise/0000").read_text())
    row[field] = value
    store.write(row)  # a fresh digest: only the schema check can catch it
    counting = _Counting()
    with pytest.warns(ResultsStoreWarning, match=f"cruise__0000.json.*{reason}"):
        _run(tmp_path, counting)
    assert counting.built == ["cruise/0000"]


def test_a_moved_results_folder_is_reused(tmp_path):
    first = tmp_path / "first"
    args = ["simulate", "planner=constant_velocity", ONE, "workers=1"]
    assert main(args + [f"output_dir={first}"]) == 0
    row_file = "cut_in__10000.json"
    before = (first / row_file).read_text()
    moved = tmp_path / "moved"
    shutil.move(str(first), str(moved))
    assert main(args + [f"output_dir={moved}"]) == 0
    assert (moved / row_file).read_text() == before  # read back, not recomputed (timings would differ)
