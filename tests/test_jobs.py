"""The job runner: per-task isolation, ordered results, a dead worker, interrupts, threads per worker."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import List, Optional, Tuple

import pytest

from betop_planner.common.interrupts import RunInterrupted
from betop_planner.common.jobs import JobOptions, JobResult, JobsError, WorkerSetupError, run_jobs

#: [s] how fast a stopped run must exit
STOP_WITHIN_S = 5.0
#: [s] the longest spawned workers may take to deliver their first results on a busy machine
FIRST_RESULTS_WITHIN_S = 120.0
#: [s] how long a task waits for the flag that releases it
FLAG_WAIT_S = 60.0
POLL_S = 0.02


class Doubler:
    """Doubles a number; raises on ``"bad"``, interrupts on ``"interrupt"``, kills its process on ``"die"``."""

    def __call__(self, task: object) -> int:
        if task == "bad":
            raise ValueError("boom on purpose")
        if task == "interrupt":
            raise KeyboardInterrupt
        if task == "die":
            os._exit(3)
        return 2 * int(task)  # type: ignore[call-overload]


def doubler() -> Doubler:
    """:return: a worker (the factory the runner calls once per process)."""
    return Doubler()


def no_worker() -> Doubler:
    """A worker factory that fails (a model file that is missing)."""
    raise FileNotFoundError("no weights here")


class Waiter:
    """Returns its task's value once the task's flag file exists (None: at once)."""

    def __call__(self, task: Tuple[int, Optional[str]]) -> int:
        value, flag = task
        deadline = time.monotonic() + FLAG_WAIT_S
        while flag is not None and not os.path.exists(flag) and time.monotonic() < deadline:
            time.sleep(POLL_S)
        return value


def waiter() -> Waiter:
    """:return: a :class:`Waiter`."""
    return Waiter()


class ThreadCount:
    """Reports torch's thread count in its process (its factory imports torch, as a planner's would)."""

    def __init__(self) -> None:
        import torch

        self.torch = torch

    def __call__(self, task: object) -> int:
        return int(self.torch.get_num_threads())


@pytest.mark.parametrize("workers", [1, 2])
def test_a_raising_task_is_an_error_result_and_the_others_finish(workers):
    seen: List[JobResult] = []
    results = run_jobs(doubler, [1, "bad", 3, 4], JobOptions(workers=workers), on_result=seen.append)
    assert [r.index for r in results] == [0, 1, 2, 3]
    assert [r.value for r in results] == [2, None, 6, 8]
    assert [r.ok for r in results] == [True, False, True, True]
    bad = results[1]
    assert isinstance(bad.exception, ValueError) and "boom on purpose" in bad.error
    assert sorted(r.index for r in seen) == [0, 1, 2, 3]  # every result went to on_result, once


def test_results_come_back_in_task_order_whatever_order_they_finish_in(tmp_path):
    flag = tmp_path / "release"
    arrived: List[int] = []

    def keep(result: JobResult) -> None:
        arrived.append(result.index)
        if result.index == 3:  # task 0 waits for this: it finishes last
            flag.touch()

    tasks = [(10, str(flag)), (11, None), (12, None), (13, None)]
    results = run_jobs(waiter, tasks, JobOptions(workers=2), on_result=keep)
    assert arrived[-1] == 0 and sorted(arrived) == [0, 1, 2, 3]
    assert [r.index for r in results] == [0, 1, 2, 3] and [r.value for r in results] == [10, 11, 12, 13]


@pytest.mark.parametrize("workers", [1, 2])
def test_a_worker_that_cannot_be_built_fails_each_task_without_stopping_the_run(workers):
    results = run_jobs(no_worker, [1, 2, 3], JobOptions(workers=workers))
    assert [r.ok for r in results] == [False, False, False]
    for result in results:
        assert isinstance(result.exception, WorkerSetupError)
        assert "building the worker failed" in result.error and "no weights here" in result.error


def test_a_dead_worker_process_is_an_error_result_not_a_crash():
    results = run_jobs(doubler, [1, "die", 3], JobOptions(workers=2))
    assert len(results) == 3 and not results[1].ok
    assert isinstance(results[1].exception, BrokenProcessPool)
    for result, expected in zip(results, [2, None, 6]):
        assert result.value == expected if result.ok else isinstance(result.exception, BrokenProcessPool)


@pytest.mark.parametrize("workers", [1, 2])
def test_a_keyboard_interrupt_inside_a_task_stops_the_run_without_a_result_for_it(workers):
    seen: List[JobResult] = []
    with pytest.raises(RunInterrupted) as stopped:
        run_jobs(doubler, [1, "interrupt", 3], JobOptions(workers=workers), on_result=seen.append)
    assert stopped.value.signum == signal.SIGINT and stopped.value.exit_status == 130
    assert 1 not in {r.index for r in seen} and all(r.ok for r in seen)
    if workers == 1:  # in order: the one before ran, the one after never started
        assert [r.index for r in seen] == [0]


def test_what_on_result_raises_stops_the_run():
    def refuse(result: JobResult) -> None:
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        run_jobs(doubler, [1, 2, 3], JobOptions(workers=2), on_result=refuse)


def test_threads_per_worker_sets_torch_in_each_worker():
    pytest.importorskip("torch")
    results = run_jobs(ThreadCount, [0, 1], JobOptions(workers=2, threads_per_worker=1))
    assert [r.value for r in results] == [1, 1], [r.error for r in results]


def test_bad_options_are_named():
    with pytest.raises(JobsError, match="workers must be a positive integer, got 0"):
        JobOptions(workers=0)
    with pytest.raises(JobsError, match="threads_per_worker"):
        JobOptions(threads_per_worker=0)
    assert run_jobs(doubler, [], JobOptions(workers=2)) == []


# ------------------------------------------------------------------ a stop signal, in a process of its own
INTERRUPTED_RUN = textwrap.dedent(
    """
    import os, sys, time
    from betop_planner.common.interrupts import RunInterrupted
    from betop_planner.common.jobs import JobOptions, run_jobs


    class Napper:
        def __call__(self, seconds):
            time.sleep(seconds)
            return seconds


    if __name__ == "__main__":
        out = sys.argv[1]

        def keep(result):
            with open(os.path.join(out, str(result.index)), "w") as f:
                f.write(repr(result.value))

        try:
            run_jobs(Napper, [0.0, 0.0, 120.0, 120.0, 120.0], JobOptions(workers=2), on_result=keep)
        except RunInterrupted as stop:
            print(f"stopped by {stop.signal_name}", flush=True)
            sys.exit(stop.exit_status)
    """
)


def _children(pid: int) -> List[int]:
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            if int(stat.read_text().rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(stat.parent.name))
        except (OSError, ValueError, IndexError):
            continue
    return out


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"  # a zombie has exited
    except OSError:
        return False


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="reads /proc")
@pytest.mark.parametrize("signum, to_group", [(signal.SIGINT, True), (signal.SIGTERM, False)], ids=["ctrl_c", "kill"])
def test_a_stop_signal_ends_the_run_within_seconds_and_keeps_the_finished_results(tmp_path, signum, to_group):
    script = tmp_path / "run.py"
    script.write_text(INTERRUPTED_RUN)
    out = tmp_path / "results"
    out.mkdir()
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    # a session of its own: a SIGINT to the group reaches the workers too, as a terminal's Ctrl-C does
    proc = subprocess.Popen([sys.executable, str(script), str(out)], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    try:
        deadline = time.monotonic() + FIRST_RESULTS_WITHIN_S
        while len(list(out.iterdir())) < 2 and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(POLL_S)
        assert sorted(p.name for p in out.iterdir()) == ["0", "1"], proc.stderr.read().decode()[-2000:] if proc.poll() is not None else ""
        time.sleep(0.5)  # the two long tasks are running now
        workers = _children(proc.pid)
        started = time.monotonic()
        if to_group:
            os.killpg(proc.pid, signum)
        else:
            proc.send_signal(signum)
        stdout, stderr = proc.communicate(timeout=STOP_WITHIN_S)
        took = time.monotonic() - started
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 128 + signum and took < STOP_WITHIN_S, (proc.returncode, took, stderr.decode()[-2000:])
    assert stdout.decode().strip() == f"stopped by {signal.Signals(signum).name}"
    assert sorted(p.name for p in out.iterdir()) == ["0", "1"]  # the finished results, none for the cut tasks
    deadline = time.monotonic() + 3.0  # the resource tracker exits a moment after its last client
    while any(_alive(p) for p in workers) and time.monotonic() < deadline:
        time.sleep(POLL_S)
    left = [p for p in workers if _alive(p)]
    for pid in left:
        os.kill(pid, signal.SIGKILL)  # not left to the next test either
    assert not left, f"processes outlived the stopped run: {left}"
