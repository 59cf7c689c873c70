"""Run a planner over many scenarios: process pool, per-scenario isolation, resumable results.

Each worker process builds the planner (and controller) once in its initializer and reuses it for
every scenario it is given; ``planner.initialize`` is what resets it between scenarios, as in
nuPlan. Everything handed to the pool must be picklable under the ``spawn`` start method:
module-level functions, classes, or ``functools.partial`` of them.

Every scenario yields one row, also when something breaks: a log that cannot be built, a scoring
function that raises, a planner that cannot be constructed all become a row with ``error`` set
(and no metrics); a planner that fails *inside* the simulation is a row with ``failure`` set and
metrics computed on the emergency-braked run. Each row is stored as its own JSON file in
``out_dir`` the moment it is known (see :mod:`betop_planner.sim.results_store`); on a rerun with
``resume=True`` a row whose ``config_hash`` matches and whose digest and schema are intact is read
back instead of recomputed (rows with ``status == "error"`` are always recomputed: an error says
nothing about the planner, it may be transient; a row that is not intact is recomputed with a
warning naming its file).

A row: ``scenario_id, scenario_type, seed, planner, challenge, status`` (``ok`` /
``planner_failure`` / ``error``), ``metrics`` (name -> value, non-finite values stored as null),
``failure``, ``error``, ``num_planner_calls``, ``latency_p50_ms``, ``latency_p95_ms``,
``sim_overhead_s``, ``wall_s``, ``config_hash``, ``row_sha256`` (written by the store). The
timings and the digest are the only fields expected to change between two runs of the same
configuration.

A run owns its folder (:meth:`ResultsStore.claim`): it refuses a folder another live run writes or
one holding another configuration's rows, unless ``overwrite=True`` (which removes the old rows).

Ctrl-C / SIGTERM (:mod:`betop_planner.common.interrupts`): the first signal stops the run within a
few seconds: pool workers ignore SIGINT themselves (a terminal sends it to the whole process
group), the parent cancels what has not started, terminates the workers (kills the ones that do
not exit) and raises :class:`RunInterrupted` carrying every finished row, each already stored. A
scenario cut short gets no row, never an error row, so a rerun (resume) computes it. A second
signal exits at once.
"""

from __future__ import annotations

import collections
import concurrent.futures as cf
import dataclasses
import multiprocessing
import signal
import sys
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Dict, List, Mapping, Optional, Sequence, Tuple, Union

import numpy as np
from tqdm import tqdm

from betop_planner.common import interrupts
from betop_planner.common.interrupts import RunInterrupted
from betop_planner.common.parent_watch import exit_with_parent
from betop_planner.history import Challenge, SimulationHistory
from betop_planner.planners.interface import AbstractPlanner
from betop_planner.scene import ScenarioLog
from betop_planner.sim.engine import EgoController, Simulator, SimulatorConfig, planner_display_name
from betop_planner.sim.results_store import ROW_DIGEST_KEY, ResultsStore, RunOwner, run_config_hash

#: bump when a change to the simulator changes results, so stored rows are recomputed
SIM_VERSION = "1"
#: row fields that measure time and so differ between otherwise identical runs
TIMING_FIELDS = ("latency_p50_ms", "latency_p95_ms", "sim_overhead_s", "wall_s")
_MS_PER_S = 1000.0
_ERROR_TAIL_CHARS = 2000
#: [s] how often the parent looks for a stop signal while it waits for the pool's rows
STOP_POLL_S = 0.1
#: [s] how long stopped workers get to exit after SIGTERM before they are killed
STOP_GRACE_S = 1.0
#: [s] how long a killed worker is waited for
KILL_WAIT_S = 1.0

ScoreFn = Callable[[SimulationHistory], Mapping[str, float]]
#: (log, planner) -> metrics: an evaluation that replaces the closed-loop run (e.g. PDMScore at the start)
EvaluateFn = Callable[[ScenarioLog, AbstractPlanner], Mapping[str, float]]


class RunnerError(ValueError):
    """The runner was given bad arguments (the message names the argument)."""


@dataclass(frozen=True)
class ScenarioSpec:
    """Which scenario to build: a scenario type and a seed.

    :param scenario_type: scenario type name.
    :param seed: generator seed.
    """

    scenario_type: str
    seed: int

    def __post_init__(self) -> None:
        if not isinstance(self.scenario_type, str) or not self.scenario_type:
            raise RunnerError(f"ScenarioSpec.scenario_type must be a non-empty string, got {self.scenario_type!r}")
        if int(self.seed) != self.seed or self.seed < 0:
            raise RunnerError(f"ScenarioSpec.seed must be a non-negative integer, got {self.seed!r}")
        object.__setattr__(self, "seed", int(self.seed))

    @property
    def scenario_id(self) -> str:
        """:return: ``"<type>/<seed:04d>"``, the id the generator gives the log."""
        return f"{self.scenario_type}/{self.seed:04d}"

    @staticmethod
    def coerce(value: Union["ScenarioSpec", Tuple[str, int]]) -> "ScenarioSpec":
        """:param value: a spec or a (type, seed) pair. :return: the spec."""
        if isinstance(value, ScenarioSpec):
            return value
        try:
            scenario_type, seed = value
        except (TypeError, ValueError):
            raise RunnerError(f"a scenario spec must be a ScenarioSpec or a (type, seed) pair, got {value!r}") from None
        return ScenarioSpec(scenario_type, seed)


def default_log_factory(spec: ScenarioSpec) -> ScenarioLog:
    """Build a synthetic scenario with the package's generator.

    :param spec: type and seed.
    :return: the log.
    """
    from betop_planner.scenarios.generator import generate  # lazy: the runner does not need the generator

    return generate(spec.scenario_type, spec.seed)


def default_score_fn(history: SimulationHistory) -> Mapping[str, float]:
    """Score a run with the package's metrics.

    :param history: a simulation history.
    :return: metric name -> value.
    """
    from betop_planner.metrics import score_history  # lazy: the runner does not need the metrics

    return score_history(history)


@dataclass(frozen=True)
class _WorkerSetup:
    """Everything a worker needs, pickled once per worker."""

    planner_factory: Callable[[], AbstractPlanner]
    log_factory: Callable[[ScenarioSpec], ScenarioLog]
    score_fn: ScoreFn
    simulator_config: SimulatorConfig
    controller_factory: Optional[Callable[[], EgoController]]
    evaluate_fn: Optional[EvaluateFn] = None
    task: Optional[str] = None


class _Worker:
    """One process's planner and simulator, built once (the planner construction error is kept, not raised)."""

    def __init__(self, setup: _WorkerSetup, planner: Optional[AbstractPlanner] = None) -> None:
        self.setup = setup
        self.planner: Optional[AbstractPlanner] = None
        self.planner_name: Optional[str] = None
        self.build_error: Optional[str] = None
        try:
            self.planner = planner if planner is not None else setup.planner_factory()
            self.planner_name = planner_display_name(self.planner)
            controller = setup.controller_factory() if setup.controller_factory is not None else None
            self.simulator = Simulator(setup.simulator_config, controller=controller)
        except Exception:  # noqa: BLE001 - reported on every row of this worker
            self.build_error = "building the planner / controller failed:\n" + _tail(traceback.format_exc())

    def run(self, spec: ScenarioSpec, chash: str) -> Dict[str, object]:
        """Simulate and score one scenario; never raises.

        :param spec: the scenario.
        :param chash: configuration hash stored in the row.
        :return: the row.
        """
        start = time.perf_counter()
        row = _empty_row(spec, self.setup.task or self.setup.simulator_config.challenge.value, chash)
        row["planner"] = self.planner_name
        if self.build_error is not None:
            row.update(status="error", error=self.build_error)
            return row
        try:
            log = self.setup.log_factory(spec)
            if not isinstance(log, ScenarioLog):
                raise RunnerError(f"log_factory returned {type(log).__name__} for '{spec.scenario_id}', not a ScenarioLog")
            if self.setup.evaluate_fn is not None:
                row["metrics"] = {str(k): float(v) for k, v in dict(self.setup.evaluate_fn(log, self.planner)).items()}
                row["status"] = "ok"
                row["wall_s"] = time.perf_counter() - start
                return row
            history = self.simulator.run(log, self.planner)
            row["planner"] = history.planner_name
            times = history.step_times_s[np.isfinite(history.step_times_s)]
            if len(times):
                row["latency_p50_ms"] = float(np.percentile(times, 50) * _MS_PER_S)
                row["latency_p95_ms"] = float(np.percentile(times, 95) * _MS_PER_S)
            row["num_planner_calls"] = int(history.report.get("num_planner_calls", len(times)))
            row["sim_overhead_s"] = float(history.report.get("sim_overhead_s", float("nan")))
            row["failure"] = history.failure
            # a planner's own safety net (brake instead of a crash) is not a simulator failure: count it
            planner_report = history.report.get("planner_report", {})
            fallbacks = planner_report.get("num_fallbacks")
            row["planner_fallbacks"] = int(fallbacks) if isinstance(fallbacks, (int, float)) else None
            row.update(_plan_source_fields(planner_report))
            row.update(_interaction_fields(history.report.get("agents_report", {})))
            row["metrics"] = {str(k): float(v) for k, v in dict(self.setup.score_fn(history)).items()}
            row["status"] = "planner_failure" if history.failure else "ok"
        except Exception:  # noqa: BLE001 - one broken scenario must not stop the others
            row.update(status="error", error=_tail(traceback.format_exc()), metrics={})
        row["wall_s"] = time.perf_counter() - start
        return row


def _plan_source_fields(planner_report: Mapping[str, object]) -> Dict[str, object]:
    """The row fields that say where each executed step's plan came from, for planners that say it.

    :param planner_report: the planner's report at the end of the run.
    :return: ``plan_sources`` (source -> executed steps) and ``plan_source_steps`` (the source of
        every step, in order), or nothing when the planner does not report them.
    """
    counts, steps = planner_report.get("plan_sources"), planner_report.get("plan_source_steps")
    if not isinstance(counts, Mapping) or not isinstance(steps, (list, tuple)):
        return {}
    return {"plan_sources": {str(k): int(v) for k, v in counts.items()}, "plan_source_steps": [str(x) for x in steps]}


def _interaction_fields(agents_report: Mapping[str, object]) -> Dict[str, object]:
    """The row fields of the interactive closed loop, for agent policies that report them.

    :param agents_report: the agent policy's report at the end of the run.
    :return: ``ego_passed_first`` (1 / 0 / None: no conflict with a key agent) and
        ``agents_see_ego_from`` (the iteration from which the actors saw the simulated ego; None:
        never, they saw the expert), or nothing.
    """
    if "ego_passed_first" not in agents_report:
        return {}
    return {"ego_passed_first": agents_report["ego_passed_first"], "agents_see_ego_from": agents_report.get("sees_simulated_ego_from_iteration")}


def _tail(text: str) -> str:
    return text if len(text) <= _ERROR_TAIL_CHARS else "..." + text[-_ERROR_TAIL_CHARS:]


def _empty_row(spec: ScenarioSpec, task: str, chash: str) -> Dict[str, object]:
    return {
        "scenario_id": spec.scenario_id,
        "scenario_type": spec.scenario_type,
        "seed": spec.seed,
        "planner": None,
        "challenge": task,
        "status": None,
        "metrics": {},
        "failure": None,
        "error": None,
        "num_planner_calls": 0,
        "planner_fallbacks": None,
        "latency_p50_ms": None,
        "latency_p95_ms": None,
        "sim_overhead_s": None,
        "wall_s": None,
        "config_hash": chash,
    }


# per-process worker, set by the pool initializer; a process pool has no other way to keep state
# between tasks without re-pickling the planner for every scenario
_PROCESS_WORKER: Optional[_Worker] = None


def _init_process(setup: _WorkerSetup, threads_per_worker: Optional[int]) -> None:
    global _PROCESS_WORKER
    interrupts.ignore_sigint()  # the parent decides what a Ctrl-C means (it reaches the whole process group)
    exit_with_parent()  # first, so a parent killed while the planner loads leaves no orphan either
    _PROCESS_WORKER = _Worker(setup)
    torch = sys.modules.get("torch")  # only when the planner brought it in: importing torch costs seconds
    if threads_per_worker is not None and torch is not None:
        torch.set_num_threads(int(threads_per_worker))


def _run_in_process(spec: ScenarioSpec, chash: str) -> Dict[str, object]:
    if _PROCESS_WORKER is None:  # pragma: no cover - the initializer always runs first
        raise RuntimeError("worker process was not initialised")
    return _PROCESS_WORKER.run(spec, chash)


def _describe(fn: object) -> str:
    """A stable description of a factory for the config hash (qualified name and partial arguments)."""
    args = getattr(fn, "args", None)
    keywords = getattr(fn, "keywords", None)
    base = getattr(fn, "func", fn)
    name = f"{getattr(base, '__module__', '?')}.{getattr(base, '__qualname__', type(base).__name__)}"
    if args or keywords:
        name += f"(args={args!r}, kwargs={keywords!r})"
    return name


def run_scenarios(
    specs: Sequence[Union[ScenarioSpec, Tuple[str, int]]],
    planner_factory: Callable[[], AbstractPlanner],
    challenge: Union[Challenge, str],
    out_dir: Union[str, Path],
    workers: int = 1,
    resume: bool = True,
    log_factory: Optional[Callable[[ScenarioSpec], ScenarioLog]] = None,
    score_fn: Optional[ScoreFn] = None,
    controller_factory: Optional[Callable[[], EgoController]] = None,
    simulator_config: Optional[SimulatorConfig] = None,
    run_config: Optional[Mapping[str, object]] = None,
    progress: bool = True,
    threads_per_worker: Optional[int] = 1,
    evaluate_fn: Optional[EvaluateFn] = None,
    task: Optional[str] = None,
    planner: Optional[AbstractPlanner] = None,
    overwrite: bool = False,
) -> List[Dict[str, object]]:
    """Simulate a planner over scenarios and return one result row per scenario, in ``specs`` order.

    :param specs: scenarios as :class:`ScenarioSpec` or (type, seed) pairs; ids must be unique.
    :param planner_factory: builds the planner (called once per worker process).
    :param challenge: challenge (enum or name, e.g. ``"cls_nr"``).
    :param out_dir: folder of per-scenario row files.
    :param workers: processes; 1 runs in this process (no pool).
    :param resume: reuse stored rows whose config hash matches.
    :param log_factory: spec -> log; default the package's scenario generator.
    :param score_fn: history -> metrics; default ``betop_planner.metrics.score_history``.
    :param controller_factory: builds the ego controller per worker; default nuPlan's two-stage controller.
    :param simulator_config: simulator knobs; its challenge is replaced by ``challenge``.
    :param run_config: anything else that determines results (checkpoint, planner parameters); it is
        part of the config hash, so changing it recomputes every row.
    :param progress: show a tqdm progress bar.
    :param threads_per_worker: torch threads in each pool worker (when its planner uses torch), so
        N workers do not oversubscribe the cores; None leaves torch's default. Unused with workers=1.
    :param evaluate_fn: ``(log, planner) -> metrics`` run instead of the simulation and ``score_fn``
        (e.g. PDMScore at the scenario's start); rows then carry no latency or failure fields.
    :param task: the rows' ``challenge`` field when ``evaluate_fn`` is set (default: the challenge).
    :param planner: a planner the caller already built with ``planner_factory`` (e.g. to check that
        it can be built before any scenario runs); used instead of building another one when
        ``workers == 1``. The config hash is still taken from ``planner_factory``.
    :param overwrite: remove the rows already in ``out_dir`` (of any configuration) and compute every
        scenario, instead of refusing a folder that holds another configuration's rows.
    :return: rows (see the module docstring).
    :raises RunInterrupted: SIGINT / SIGTERM stopped the run; it carries the finished rows (stored).
    :raises FolderBusyError: another live run writes ``out_dir``.
    :raises FolderOwnedError: ``out_dir`` holds another configuration's rows (and not ``overwrite``).
    """
    specs = [ScenarioSpec.coerce(s) for s in specs]
    ids = [s.scenario_id for s in specs]
    dupes = sorted(i for i, n in collections.Counter(ids).items() if n > 1)
    if dupes:
        raise RunnerError(f"specs name the same scenario more than once: {dupes[:5]}")
    if int(workers) != workers or workers < 1:
        raise RunnerError(f"workers must be a positive integer, got {workers!r}")
    challenge = Challenge.parse(challenge)
    base = simulator_config or SimulatorConfig()
    sim_config = dataclasses.replace(base, challenge=challenge)
    setup = _WorkerSetup(
        planner_factory=planner_factory,
        log_factory=log_factory or default_log_factory,
        score_fn=score_fn or default_score_fn,
        simulator_config=sim_config,
        controller_factory=controller_factory,
        evaluate_fn=evaluate_fn,
        task=task if evaluate_fn is not None else None,
    )
    store = ResultsStore(out_dir)
    shared = {
        "sim_version": SIM_VERSION,
        "simulator": repr(sim_config),
        "planner": _describe(planner_factory),
        "controller": _describe(controller_factory) if controller_factory is not None else "default",
        "log_factory": _describe(setup.log_factory),
        "score_fn": _describe(setup.score_fn),
        "run_config": dict(run_config or {}),
    }
    if evaluate_fn is not None:  # only then, so closed-loop rows keep their hashes
        shared["evaluate_fn"] = _describe(evaluate_fn)
    hashes = {s.scenario_id: run_config_hash({**shared, "scenario_id": s.scenario_id}) for s in specs}

    kind = "task" if evaluate_fn is not None else "challenge"
    owner = RunOwner(f"planner={_planner_name(planner_factory)} {kind}={setup.task or challenge.value}", shared)
    rows: Dict[str, Dict[str, object]] = {}
    with interrupts.stop_on_signals(), store.claim(owner, hashes, overwrite=overwrite):
        try:
            todo: List[ScenarioSpec] = []
            for spec in specs:
                stored = store.read(spec.scenario_id, hashes[spec.scenario_id]) if resume and not overwrite else None
                if stored is not None and stored.get("status") != "error":  # errors are retried
                    rows[spec.scenario_id] = stored
                else:
                    todo.append(spec)
            desc = f"{'evaluate' if evaluate_fn else 'simulate'} {setup.task or challenge.value}"
            with tqdm(total=len(specs), initial=len(specs) - len(todo), desc=desc, disable=not progress) as bar:
                if todo and workers == 1:
                    worker = _Worker(setup, planner)
                    for spec in todo:
                        row = worker.run(spec, hashes[spec.scenario_id])  # an interrupt here leaves this scenario rowless
                        with interrupts.deferred():  # a row that is known is stored whole
                            rows[spec.scenario_id] = _finish(store, row, bar)
                elif todo:
                    _run_pool(setup, todo, hashes, min(int(workers), len(todo)), threads_per_worker, store, bar, rows)
        except KeyboardInterrupt as stop:  # RunInterrupted from the handler, or a plain Ctrl-C
            signum = stop.signum if isinstance(stop, RunInterrupted) else signal.SIGINT
            raise RunInterrupted(signum, rows=[rows[i] for i in ids if i in rows], planned=len(specs)) from None
    return [rows[i] for i in ids]


def _planner_name(factory: Callable[[], AbstractPlanner]) -> str:
    """:return: the registry name a factory builds (``partial(build_planner, "idm")``), else the factory's name."""
    args = getattr(factory, "args", None) or ()
    if args and isinstance(args[0], str):
        return args[0]
    base = getattr(factory, "func", factory)
    return str(getattr(base, "__qualname__", type(base).__name__))


def _run_pool(
    setup: _WorkerSetup,
    todo: Sequence[ScenarioSpec],
    hashes: Mapping[str, str],
    workers: int,
    threads_per_worker: Optional[int],
    store: ResultsStore,
    bar: object,
    rows: Dict[str, Dict[str, object]],
) -> None:
    """Run ``todo`` on a spawn pool, storing each row into ``rows`` as it arrives.

    On any exception (a stop signal above all) the pool is stopped at once rather than drained,
    and the rows that finished meanwhile are kept before the exception goes on.
    """
    pool = cf.ProcessPoolExecutor(
        max_workers=workers,
        mp_context=multiprocessing.get_context("spawn"),
        initializer=_init_process,
        initargs=(setup, threads_per_worker),
    )
    futures: Dict[cf.Future, ScenarioSpec] = {}
    try:
        # a stop signal is only recorded in here and raised when the block ends: raised inside the
        # executor's own locks (submit, wait) it could leave one held and the cleanup below would hang
        with interrupts.deferred():
            with interrupts.children_ignore_sigint():  # the workers are started by these submits
                for spec in todo:
                    futures[pool.submit(_run_in_process, spec, hashes[spec.scenario_id])] = spec
            remaining = set(futures)
            while remaining and not interrupts.stop_pending():
                done, remaining = cf.wait(remaining, timeout=STOP_POLL_S, return_when=cf.FIRST_COMPLETED)
                for future in done:
                    spec = futures[future]
                    rows[spec.scenario_id] = _finish(store, _pool_row(future, spec, setup, hashes[spec.scenario_id]), bar)
        pool.shutdown(wait=True)
    except BaseException:
        with interrupts.deferred():
            _stop_pool(pool)
            _keep_finished(futures, store, bar, rows)
        raise


def _pool_row(future: cf.Future, spec: ScenarioSpec, setup: _WorkerSetup, chash: str) -> Dict[str, object]:
    """:return: a finished future's row; a dead worker process is this scenario's error row.

    :raises RunInterrupted: the worker was interrupted: the run stops, the scenario gets no row.
    """
    try:
        return future.result()
    except KeyboardInterrupt as stop:
        raise stop if isinstance(stop, RunInterrupted) else RunInterrupted(signal.SIGINT) from None
    except Exception:  # noqa: BLE001 - a dead worker process is this scenario's error
        row = _empty_row(spec, setup.task or setup.simulator_config.challenge.value, chash)
        row.update(status="error", error=_tail(traceback.format_exc()))
        return row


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


def _keep_finished(futures: Mapping[cf.Future, ScenarioSpec], store: ResultsStore, bar: object, rows: Dict[str, Dict[str, object]]) -> None:
    """Store the rows that had arrived but were not stored yet when the run stopped (not the failed or cancelled ones)."""
    for future, spec in futures.items():
        if spec.scenario_id in rows or not future.done() or future.cancelled() or future.exception() is not None:
            continue
        row = future.result()
        if isinstance(row, dict):
            rows[spec.scenario_id] = _finish(store, row, bar)


def _finish(store: ResultsStore, row: Dict[str, object], bar: object) -> Dict[str, object]:
    """Store a row, advance the bar, return the row as stored (JSON round trip, so reruns compare equal)."""
    store.write(row)
    bar.update(1)
    stored = store.read(str(row["scenario_id"]))
    return stored if stored is not None else row


def strip_timings(row: Mapping[str, object]) -> Dict[str, object]:
    """:param row: a result row. :return: the row without its timing fields and digest (for comparing runs)."""
    return {k: v for k, v in row.items() if k not in TIMING_FIELDS and k != ROW_DIGEST_KEY}
