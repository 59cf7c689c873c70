"""Ctrl-C / SIGTERM stop a run promptly, keep what finished, leave no worker, and resume to the same rows."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from typing import Dict, List, Optional, Set

import pytest
import sim_fixtures as sf

from betop_planner.app.cli import main, resume_command
from betop_planner.history import Challenge
from betop_planner.metrics import write_results
from betop_planner.sim.results_store import ResultsStore
from betop_planner.sim.runner import RunInterrupted, ScenarioSpec, SimulationRun, run_scenarios, strip_timings

pytestmark = pytest.mark.skipif(not Path("/proc").is_dir(), reason="reads /proc")

#: a cheap planner over a few scenarios (each well under 2 s), enough that a run is mid-way at its first row
SCENARIOS = "cut_in:10000-10002,stop_and_go:10000-10002"
SCENARIO_IDS = [f"{t}/{s}" for t in ("cut_in", "stop_and_go") for s in range(10000, 10003)]
#: [s] how fast a stopped run must exit
STOP_WITHIN_S = 5.0
#: [s] the longest a run may take to write its first row (spawning workers on a busy machine)
FIRST_ROW_WITHIN_S = 120.0
#: [s] the resource tracker exits once its last client's pipe closes: a moment after the parent
TRACKER_GRACE_S = 3.0
POLL_S = 0.02


def _command(out: Path, command: str = "simulate") -> List[str]:
    return [
        sys.executable,
        "-m",
        "betop_planner.app.cli",
        command,
        "planner=constant_velocity",
        f"scenarios={SCENARIOS}",
        "workers=2",
        f"output_dir={out}",
    ]


def _env() -> dict:
    return {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}


def _descendants(pid: int) -> Set[int]:
    """:return: every live process below ``pid`` (psutil when installed, else /proc)."""
    try:
        import psutil
    except ImportError:
        psutil = None
    if psutil is not None:
        try:
            return {p.pid for p in psutil.Process(pid).children(recursive=True)}
        except psutil.NoSuchProcess:
            return set()
    parents = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            parents[int(stat.parent.name)] = int(stat.read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, ValueError, IndexError):
            continue
    found: Set[int] = set()
    frontier = {pid}
    while frontier:
        frontier = {child for child, parent in parents.items() if parent in frontier} - found
        found |= frontier
    return found


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"  # a zombie has exited


def _is_worker(pid: int) -> bool:
    try:
        return b"spawn_main" in Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return False


def _row_files(out: Path) -> Set[str]:
    return {p.name for p in out.glob("*__*.json")}


def _start_and_wait_for_first_row(out: Path, command: str = "simulate") -> subprocess.Popen:
    # a session of its own: the SIGINT below goes to the whole group, as a terminal's Ctrl-C does
    proc = subprocess.Popen(_command(out, command), env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    deadline = time.monotonic() + FIRST_ROW_WITHIN_S
    while not (out.is_dir() and _row_files(out)) and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(POLL_S)
    if not _row_files(out):
        proc.kill()
        raise AssertionError(f"no row within {FIRST_ROW_WITHIN_S} s: {proc.communicate()[1].decode()[-2000:]}")
    return proc


def _stop(proc: subprocess.Popen, signals: List[int], to_group: bool) -> tuple:
    """Send the signals and wait for the exit. :return: (rc, seconds to exit, stderr, {pid below it before: is a worker})."""
    below = {pid: _is_worker(pid) for pid in _descendants(proc.pid)}
    started = time.monotonic()
    for i, signum in enumerate(signals):
        if i:
            time.sleep(0.05)
        if to_group:
            os.killpg(proc.pid, signum)
        else:
            proc.send_signal(signum)
    try:
        _, err = proc.communicate(timeout=STOP_WITHIN_S)
    except subprocess.TimeoutExpired:
        proc.kill()
        for pid in _descendants(proc.pid):
            os.kill(pid, signal.SIGKILL)
        raise AssertionError(f"still running {STOP_WITHIN_S} s after {signals}") from None
    return proc.returncode, time.monotonic() - started, err.decode(), below


def _assert_nothing_left(below: Dict[int, bool]) -> None:
    assert sum(below.values()) == 2, f"expected two pool workers, saw {below}"
    workers = [p for p, worker in below.items() if worker and _alive(p)]
    assert not workers, f"workers outlived the parent: {workers}"
    deadline = time.monotonic() + TRACKER_GRACE_S
    while any(_alive(p) for p in below) and time.monotonic() < deadline:
        time.sleep(POLL_S)
    left = [p for p in below if _alive(p)]
    for pid in left:
        os.kill(pid, signal.SIGKILL)  # not left to the next test either
    assert not left, f"processes outlived the parent: {left}"


def _summary(out: Path) -> dict:
    return json.loads((out / "metrics_summary.json").read_text())


def _stored_rows(out: Path) -> List[Optional[dict]]:
    store = ResultsStore(out)
    return [store.read(i) for i in SCENARIO_IDS]


needs_two_cores = pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="workers=2 is capped to 1 on one core")


@pytest.mark.slow
@needs_two_cores
def test_ctrl_c_stops_a_two_worker_run_keeps_its_rows_and_resumes_to_the_same_rows(tmp_path):
    out = tmp_path / "run"
    proc = _start_and_wait_for_first_row(out)
    seen = _row_files(out)
    rc, took, err, below = _stop(proc, [signal.SIGINT], to_group=True)
    assert rc == 130 and took < STOP_WITHIN_S, (rc, took, err[-2000:])
    _assert_nothing_left(below)
    kept = _row_files(out)
    assert seen <= kept and 0 < len(kept) < len(SCENARIO_IDS)
    rows = [r for r in _stored_rows(out) if r is not None]
    assert len(rows) == len(kept) and all(r["status"] == "ok" for r in rows)  # no interrupt became an error row
    summary = _summary(out)
    assert summary["partial"] is True
    assert summary["num_scenarios_finished"] == len(kept) and summary["num_scenarios_planned"] == len(SCENARIO_IDS)
    assert len(summary["scenarios"]) == len(kept)
    lines = [line for line in err.replace("\r", "\n").splitlines() if "to resume" in line]
    assert len(lines) == 1 and "stopped by SIGINT" in lines[0] and f"of {len(SCENARIO_IDS)} scenarios" in lines[0], err[-2000:]
    assert lines[0].endswith(" ".join(["betop simulate"] + _command(out)[4:]))

    # the same command resumes and finishes; its rows are those of a run never interrupted
    written = {name: (out / name).stat().st_mtime_ns for name in kept}
    done = subprocess.run(_command(out), env=_env(), capture_output=True, timeout=600)
    assert done.returncode == 0, done.stderr.decode()[-2000:]
    assert _summary(out)["partial"] is False and _summary(out)["num_scenarios_finished"] == len(SCENARIO_IDS)
    assert {name: (out / name).stat().st_mtime_ns for name in kept} == written  # read back, not recomputed
    reference = tmp_path / "reference"
    assert main(["simulate", "planner=constant_velocity", f"scenarios={SCENARIOS}", "workers=1", f"output_dir={reference}"]) == 0
    assert [strip_timings(r) for r in _stored_rows(out)] == [strip_timings(r) for r in _stored_rows(reference)]


@pytest.mark.slow
@needs_two_cores
@pytest.mark.parametrize("command", ["simulate", "pdm_score"])
def test_sigterm_stops_the_run_with_143_and_a_partial_summary(tmp_path, command):
    out = tmp_path / "run"
    proc = _start_and_wait_for_first_row(out, command)
    rc, took, err, below = _stop(proc, [signal.SIGTERM], to_group=False)  # `kill <pid>`: the parent alone
    assert rc == 143 and took < STOP_WITHIN_S, (rc, took, err[-2000:])
    _assert_nothing_left(below)
    assert _summary(out)["partial"] is True
    assert all(r is None or r["status"] == "ok" for r in _stored_rows(out))
    assert f"betop {command}: stopped by SIGTERM" in err


SECOND_SIGNAL_SCRIPT = textwrap.dedent(
    """
    import os, signal, time
    from betop_planner.common.interrupts import RunInterrupted, stop_on_signals

    with stop_on_signals():
        try:
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(30)
        except RunInterrupted:
            os.kill(os.getpid(), signal.SIGINT)  # a second Ctrl-C while the first is handled: out at once
            time.sleep(30)
    """
)


def test_a_second_ctrl_c_exits_at_once(tmp_path):
    started = time.monotonic()
    done = subprocess.run([sys.executable, "-c", SECOND_SIGNAL_SCRIPT], env=_env(), capture_output=True, timeout=60)
    assert done.returncode == 130 and b"SIGINT again: stopping now" in done.stderr
    assert time.monotonic() - started < 20  # the interpreter's start, not the 30 s sleeps


class InterruptingLogFactory:
    """Builds the fixture logs, but raises KeyboardInterrupt for one scenario (as a worker hit by Ctrl-C would)."""

    def __init__(self, interrupted: str) -> None:
        self.interrupted = interrupted

    def __call__(self, spec):
        if spec.scenario_id == self.interrupted:
            raise KeyboardInterrupt
        return sf.log_from_spec(spec)


@pytest.mark.parametrize("workers", [1, 2])
def test_a_keyboard_interrupt_inside_a_scenario_stops_the_run_and_is_no_error_row(tmp_path, workers):
    specs = [("cruise", 0), ("cruise", 1), ("cruise", 2)]
    with pytest.raises(RunInterrupted) as stopped:
        run_scenarios(
            specs,
            SimulationRun(
                sf.make_planner,
                Challenge.CLOSED_LOOP_NONREACTIVE,
                tmp_path,
                workers=workers,
                log_factory=InterruptingLogFactory("cruise/0001"),
                score_fn=sf.score,
                controller_factory=sf.make_controller,
                progress=False,
            ),
        )
    stop = stopped.value
    assert stop.signum == signal.SIGINT and stop.exit_status == 130 and stop.planned == 3
    assert not ResultsStore(tmp_path).path("cruise/0001").exists()  # cut short: no row, so a rerun computes it
    assert all(r["status"] == "ok" for r in stop.rows)
    for row in stop.rows:  # every row it reports is stored
        assert ResultsStore(tmp_path).read(str(row["scenario_id"])) is not None
    if workers == 1:  # in order: the one before ran, the one after never started
        assert [r["scenario_id"] for r in stop.rows] == [ScenarioSpec("cruise", 0).scenario_id]


def test_a_partial_summary_is_marked_with_its_counts(tmp_path):
    rows = [{"scenario": "a/1", "scenario_type": "a", "score": 1.0}, {"scenario": "a/2", "scenario_type": "a", "score": 0.0}]
    _, json_path = write_results(rows, tmp_path, num_planned=5)
    summary = json.loads(json_path.read_text())
    assert summary["partial"] is True and summary["num_scenarios_finished"] == 2 and summary["num_scenarios_planned"] == 5
    assert summary["aggregate"]["num_scenarios"] == 2  # the aggregate is over what finished
    write_results(rows, tmp_path)
    assert json.loads(json_path.read_text())["partial"] is False


def test_the_resume_hint_drops_what_would_start_the_run_over():
    overrides = ["planner=idm", "scenarios='cut_in:1,cut_in:2'", "resume=false", "overwrite=true", "output_dir=runs/a b"]
    assert resume_command("simulate", overrides) == "betop simulate planner=idm scenarios=cut_in:1,cut_in:2 'output_dir=runs/a b'"
