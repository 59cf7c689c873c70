"""One job runner: picklable tasks over a spawn process pool (or this process), one result per task, in order.

The scenario runner (:mod:`betop_planner.sim.runner`), the feature cache build
(:mod:`betop_planner.training.cache`) and PDMScore over nuPlan scenarios
(:mod:`betop_planner.nuplan.plugin.pdm_score`) all run through :func:`run_jobs`; what each keeps for
itself is its store (which tasks are done already, where a result goes) and what a result means.

A run is a worker factory and a list of tasks. The factory (``make_worker``) is called once per
worker process (once in this process with ``workers=1``) and returns the worker, a callable that
turns one task into its result; so a planner or a model is loaded once per process, not once per
task. With ``workers > 1`` everything crosses a ``spawn`` boundary (torch and the devkit are not
fork-safe): the factory, the tasks and the results must be picklable (module-level functions and
classes, or ``functools.partial`` of them).

What the runner owns:

- **isolation**: a task that raises an ``Exception`` becomes an error :class:`JobResult` (the
  traceback as text, the exception object beside it) and the other tasks go on; so does every task
  of a worker whose factory raised (:class:`WorkerSetupError`), and every unfinished task of a pool
  whose worker process died (``BrokenProcessPool``);
- **order**: :func:`run_jobs` returns the results in task order, whatever order they finish in;
  ``on_result`` sees each one the moment it is known (finishing order), to store it;
- **progress**: one tqdm bar over the tasks (plus those a resumed run found done);
- **parent watch**: pool workers exit when this process dies (:mod:`betop_planner.common.parent_watch`),
  also while their factory is still loading;
- **threads**: each pool worker's torch threads (when its worker brought torch in), so N workers
  do not oversubscribe the cores;
- **interrupts** (:mod:`betop_planner.common.interrupts`): the first SIGINT / SIGTERM stops the run
  within a few seconds: pool workers ignore SIGINT themselves (a terminal sends it to the whole
  process group), the parent cancels what has not started, terminates the workers (kills the ones
  that do not exit), hands every result that had arrived to ``on_result`` and raises
  :class:`~betop_planner.common.interrupts.RunInterrupted`. A task cut short gets no result, never
  an error result, so a resumed run computes it. A ``KeyboardInterrupt`` raised by a task stops
  the run the same way. A second signal exits at once. ``on_result`` runs with the first signal
  held (:func:`~betop_planner.common.interrupts.deferred`): a result that is known is stored whole.

It imports nothing above ``common/``.
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing
import signal
import sys
import time
import traceback
from dataclasses import dataclass, field
from typing import Callable, Dict, Generic, List, NoReturn, Optional, Sequence, TypeVar

from tqdm import tqdm

from betop_planner.common import interrupts
from betop_planner.common.interrupts import RunInterrupted
from betop_planner.common.parent_watch import exit_with_parent

#: [s] how often the parent looks for a stop signal while it waits for the pool's results
STOP_POLL_S = 0.1
#: [s] how long stopped workers get to exit after SIGTERM before they are killed
STOP_GRACE_S = 1.0
#: [s] how long a killed worker is waited for
KILL_WAIT_S = 1.0
#: the start method of every pool: torch and the nuPlan devkit are not fork-safe
START_METHOD = "spawn"

T = TypeVar("T")  # a task
R = TypeVar("R")  # a task's result

#: builds one worker, a task -> result callable (called once per worker process)
WorkerFactory = Callable[[], Callable[[T], R]]


class JobsError(ValueError):
    """The job runner was given bad options (the message names the option)."""


class WorkerSetupError(RuntimeError):
    """A worker could not be built; every task given to it carries this (the message holds the traceback)."""


@dataclass(frozen=True)
class JobOptions:
    """How a run goes (never what it computes: nothing here may change a result).

    :param workers: processes; 1 runs every task in this process, in order (no pool).
    :param threads_per_worker: torch threads in each pool worker (when its worker uses torch);
        None leaves torch's default. Unused with ``workers=1``.
    :param progress: show a tqdm progress bar.
    :param description: the bar's label.
    :param done_before: tasks an earlier run finished (a resumed run's), counted on the bar as done.
    """

    workers: int = 1
    threads_per_worker: Optional[int] = 1
    progress: bool = False
    description: str = ""
    done_before: int = 0

    def __post_init__(self) -> None:
        if int(self.workers) != self.workers or self.workers < 1:
            raise JobsError(f"workers must be a positive integer, got {self.workers!r}")
        object.__setattr__(self, "workers", int(self.workers))
        if self.threads_per_worker is not None and (int(self.threads_per_worker) != self.threads_per_worker or self.threads_per_worker < 1):
            raise JobsError(f"threads_per_worker must be a positive integer or None, got {self.threads_per_worker!r}")
        if int(self.done_before) != self.done_before or self.done_before < 0:
            raise JobsError(f"done_before must be a non-negative integer, got {self.done_before!r}")


@dataclass(frozen=True)
class JobResult(Generic[R]):
    """One task's outcome: its value, or the error it raised.

    :param index: the task's position in the run's task list.
    :param value: what the worker returned (None on error).
    :param error: None, or the traceback of what went wrong, as text.
    :param exception: the exception itself (in this process; for callers that re-raise it).
    """

    index: int
    value: Optional[R] = None
    error: Optional[str] = None
    exception: Optional[BaseException] = field(default=None, compare=False, repr=False)

    @property
    def ok(self) -> bool:
        """:return: whether the task returned a value."""
        return self.error is None


class _UnbuiltWorker:
    """Stands in for a worker whose factory raised: every task it is given fails with that error."""

    def __init__(self, text: str) -> None:
        self.text = text

    def __call__(self, task: object) -> NoReturn:
        raise WorkerSetupError(self.text)


def _build_worker(make_worker: WorkerFactory[T, R]) -> Callable[[T], R]:
    """:return: the worker, or a stand-in failing every task with the factory's traceback (never raises an ``Exception``)."""
    try:
        return make_worker()
    except Exception:  # noqa: BLE001 - reported on every task of this worker
        return _UnbuiltWorker("building the worker failed:\n" + traceback.format_exc())


def _run_here(worker: Callable[[T], R], task: T, index: int) -> JobResult[R]:
    """Run one task in this process; an ``Exception`` is its error result (a ``KeyboardInterrupt`` goes on)."""
    try:
        return JobResult(index, value=worker(task))
    except Exception as error:  # noqa: BLE001 - one broken task must not stop the others
        return JobResult(index, error=traceback.format_exc(), exception=error)


# per-process worker, set by the pool initializer; a process pool has no other way to keep state
# between tasks without re-pickling the worker (a planner, a model) for every task
_PROCESS_WORKER: Optional[Callable[[object], object]] = None


def _init_process(make_worker: WorkerFactory, threads_per_worker: Optional[int]) -> None:
    global _PROCESS_WORKER
    interrupts.ignore_sigint()  # the parent decides what a Ctrl-C means (it reaches the whole process group)
    exit_with_parent()  # before the factory, so a parent killed while a model loads leaves no orphan either
    _PROCESS_WORKER = _build_worker(make_worker)
    torch = sys.modules.get("torch")  # only when the worker brought it in: importing torch costs seconds
    if threads_per_worker is not None and torch is not None:
        torch.set_num_threads(int(threads_per_worker))


def _run_in_process(task: object) -> object:
    if _PROCESS_WORKER is None:  # pragma: no cover - the initializer always runs first
        raise RuntimeError("worker process was not initialised")
    return _PROCESS_WORKER(task)


def run_jobs(
    make_worker: WorkerFactory[T, R],
    tasks: Sequence[T],
    options: JobOptions = JobOptions(),
    on_result: Optional[Callable[[JobResult[R]], None]] = None,
) -> List[JobResult[R]]:
    """Run every task and return one result per task, in ``tasks`` order.

    :param make_worker: builds a worker, ``task -> result``; called once per process.
    :param tasks: the tasks (picklable with ``workers > 1``).
    :param options: workers, threads, progress.
    :param on_result: called in this process with each result as it arrives (finishing order),
        with the first stop signal held, e.g. to store it; what it raises stops the run.
    :return: the results (``result.index == i`` for ``tasks[i]``).
    :raises RunInterrupted: SIGINT / SIGTERM (or a task's ``KeyboardInterrupt``) stopped the run;
        every result that had arrived went to ``on_result`` first.
    """
    results: Dict[int, JobResult[R]] = {}
    tasks = list(tasks)
    with interrupts.stop_on_signals():
        try:
            total = options.done_before + len(tasks)
            with tqdm(total=total, initial=options.done_before, desc=options.description, disable=not options.progress) as bar:

                def deliver(result: JobResult[R]) -> None:
                    results[result.index] = result
                    if on_result is not None:
                        on_result(result)
                    bar.update(1)

                if tasks and options.workers == 1:
                    worker = _build_worker(make_worker)
                    for index, task in enumerate(tasks):
                        result = _run_here(worker, task, index)  # an interrupt here leaves this task without a result
                        with interrupts.deferred():
                            deliver(result)
                elif tasks:
                    _run_pool(make_worker, tasks, options, deliver, results)
        except KeyboardInterrupt as stop:  # RunInterrupted from the handler, or a task's plain KeyboardInterrupt
            if isinstance(stop, RunInterrupted):
                raise
            raise RunInterrupted(signal.SIGINT) from None
    return [results[i] for i in range(len(tasks))]


def _run_pool(
    make_worker: WorkerFactory,
    tasks: Sequence[object],
    options: JobOptions,
    deliver: Callable[[JobResult], None],
    results: Dict[int, JobResult],
) -> None:
    """Run ``tasks`` on a spawn pool, delivering each result as it arrives.

    On any exception (a stop signal above all) the pool is stopped at once rather than drained,
    and the results that had arrived meanwhile are delivered before the exception goes on.
    """
    pool = cf.ProcessPoolExecutor(
        max_workers=min(options.workers, len(tasks)),
        mp_context=multiprocessing.get_context(START_METHOD),
        initializer=_init_process,
        initargs=(make_worker, options.threads_per_worker),
    )
    futures: Dict[cf.Future, int] = {}
    try:
        # a stop signal is only recorded in here and raised when the block ends: raised inside the
        # executor's own locks (submit, wait) it could leave one held and the cleanup below would hang
        with interrupts.deferred():
            with interrupts.children_ignore_sigint():  # the workers are started by these submits
                for index, task in enumerate(tasks):
                    futures[pool.submit(_run_in_process, task)] = index
            remaining = set(futures)
            while remaining and not interrupts.stop_pending():
                done, remaining = cf.wait(remaining, timeout=STOP_POLL_S, return_when=cf.FIRST_COMPLETED)
                for future in sorted(done, key=futures.__getitem__):  # several at once: in task order
                    deliver(_pool_result(future, futures[future]))
        pool.shutdown(wait=True)
    except BaseException:
        with interrupts.deferred():
            _stop_pool(pool)
            _deliver_finished(futures, deliver, results)
        raise


def _pool_result(future: cf.Future, index: int) -> JobResult:
    """:return: a finished future's result; an exception (raised by the task, or a dead worker process) is its error.

    :raises RunInterrupted: the task was interrupted: the run stops, the task gets no result.
    """
    try:
        return JobResult(index, value=future.result())
    except KeyboardInterrupt as stop:
        raise stop if isinstance(stop, RunInterrupted) else RunInterrupted(signal.SIGINT) from None
    except Exception as error:  # noqa: BLE001 - the remote traceback is the error's cause, kept in the text
        return JobResult(index, error=traceback.format_exc(), exception=error)


def _stop_pool(pool: cf.ProcessPoolExecutor) -> None:
    """Stop a pool now: cancel what has not started, terminate the workers, kill those that linger."""
    # the executor has no public way to stop running tasks; its process table is the only handle
    processes = list((getattr(pool, "_processes", None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for process in processes:
        if process.is_alive():
            process.terminate()
    deadline = time.monotonic() + STOP_GRACE_S
    for process in processes:
        process.join(max(deadline - time.monotonic(), 0.0))
        if process.is_alive():
            process.kill()
            process.join(KILL_WAIT_S)


def _deliver_finished(futures: Dict[cf.Future, int], deliver: Callable[[JobResult], None], results: Dict[int, JobResult]) -> None:
    """Deliver the results that had arrived but were not delivered when the run stopped (not the failed or cancelled ones)."""
    for future, index in sorted(futures.items(), key=lambda item: item[1]):
        if index in results or not future.done() or future.cancelled() or future.exception() is not None:
            continue
        deliver(JobResult(index, value=future.result()))


__all__ = ["JobOptions", "JobResult", "JobsError", "WorkerFactory", "WorkerSetupError", "run_jobs"]
