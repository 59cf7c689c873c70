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

What a run is, is one :class:`SimulationRun` (planner, challenge, folder, workers, ...); the process
pool, the parent watch, the threads per worker and Ctrl-C / SIGTERM are the job runner's
(:mod:`betop_planner.common.jobs`): the first signal stops the run within a few seconds and raises
:class:`RunInterrupted` carrying every finished row, each already stored. A scenario cut short gets
no row, never an error row, so a rerun (resume) computes it. A second signal exits at once.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import signal
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence, Tuple, Union

import numpy as np

from betop_planner.common import interrupts
from betop_planner.common.interrupts import RunInterrupted
from betop_planner.common.jobs import JobOptions, JobResult, run_jobs
from betop_planner.history import Challenge, SimulationHistory
from betop_planner.planners.interface import AbstractPlanner
from betop_planner.scene import ScenarioLog
from betop_planner.sim.engine import EgoController, Simulator, SimulatorConfig, planner_display_name
from betop_planner.sim.idm_agents import IDM_AGENTS_VERSION
from betop_planner.sim.results_store import ROW_DIGEST_KEY, ResultsStore, RunOwner, run_config_hash

#: bump when a change to the simulator changes results, so stored rows are recomputed
SIM_VERSION = "1"
#: row fields that measure time and so differ between otherwise identical runs
TIMING_FIELDS = ("latency_p50_ms", "latency_p95_ms", "sim_overhead_s", "wall_s")
_MS_PER_S = 1000.0
_ERROR_TAIL_CHARS = 2000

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

    def __call__(self, task: Tuple[ScenarioSpec, str]) -> Dict[str, object]:
        """:param task: (scenario, configuration hash). :return: the row (see :meth:`run`)."""
        return self.run(*task)

    def run(self, spec: ScenarioSpec, chash: str) -> Dict[str, object]:
        """Simulate and score one scenario; never raises an ``Exception``.

        :param spec: the scenario.
        :param chash: configuration hash stored in the row.
        :return: the row.
        """
        start = time.perf_counter()
        row = _empty_row(spec, self.setup.task or self.setup.simulator_config.challenge.value, chash)
        row["planner"] = self.planner_name
        planner = self.planner
        if self.build_error is not None or planner is None:
            row.update(status="error", error=self.build_error)
            return row
        try:
            log = self.setup.log_factory(spec)
            if not isinstance(log, ScenarioLog):
                raise RunnerError(f"log_factory returned {type(log).__name__} for '{spec.scenario_id}', not a ScenarioLog")
            if self.setup.evaluate_fn is not None:
                row["metrics"] = {str(k): float(v) for k, v in dict(self.setup.evaluate_fn(log, planner)).items()}
                row["status"] = "ok"
                row["wall_s"] = time.perf_counter() - start
                return row
            history = self.simulator.run(log, planner)
            report: Mapping[str, Any] = history.report
            row["planner"] = history.planner_name
            times = history.step_times_s[np.isfinite(history.step_times_s)]
            if len(times):
                row["latency_p50_ms"] = float(np.percentile(times, 50) * _MS_PER_S)
                row["latency_p95_ms"] = float(np.percentile(times, 95) * _MS_PER_S)
            row["num_planner_calls"] = int(report.get("num_planner_calls", len(times)))
            row["sim_overhead_s"] = float(report.get("sim_overhead_s", float("nan")))
            row["failure"] = history.failure
            # a planner's own safety net (brake instead of a crash) is not a simulator failure: count it
            planner_report = report.get("planner_report", {})
            fallbacks = planner_report.get("num_fallbacks")
            row["planner_fallbacks"] = int(fallbacks) if isinstance(fallbacks, (int, float)) else None
            row.update(_plan_source_fields(planner_report))
            row.update(_interaction_fields(report.get("agents_report", {})))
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


def _describe(fn: object) -> str:
    """A stable description of a factory for the config hash (qualified name and partial arguments)."""
    args = getattr(fn, "args", None)
    keywords = getattr(fn, "keywords", None)
    base = getattr(fn, "func", fn)
    name = f"{getattr(base, '__module__', '?')}.{getattr(base, '__qualname__', type(base).__name__)}"
    if args or keywords:
        name += f"(args={args!r}, kwargs={keywords!r})"
    return name


@dataclass(frozen=True)
class SimulationRun:
    """One run of :func:`run_scenarios`: what it computes (the planner, the challenge, the factories,
    the simulator and ``run_config``, all in the rows' config hash) and how it goes (folder, workers,
    resume, progress: none of which changes a row).

    :param planner_factory: builds the planner (called once per worker process).
    :param challenge: challenge (enum or name, e.g. ``"cls_nr"``).
    :param out_dir: folder of per-scenario row files.
    :param workers: processes; 1 runs in this process (no pool).
    :param resume: reuse stored rows whose config hash matches.
    :param overwrite: remove the rows already in ``out_dir`` (of any configuration) and compute every
        scenario, instead of refusing a folder that holds another configuration's rows.
    :param log_factory: spec -> log; default the package's scenario generator.
    :param score_fn: history -> metrics; default ``betop_planner.metrics.score_history``.
    :param controller_factory: builds the ego controller per worker; default (None) nuPlan's two-stage controller.
    :param simulator_config: simulator knobs; its challenge is replaced by ``challenge``.
    :param run_config: anything else that determines results (checkpoint, planner parameters); it is
        part of the config hash, so changing it recomputes every row.
    :param progress: show a tqdm progress bar.
    :param threads_per_worker: torch threads in each pool worker (when its planner uses torch), so
        N workers do not oversubscribe the cores; None leaves torch's default. Unused with workers=1.
    :param evaluate_fn: ``(log, planner) -> metrics`` run instead of the simulation and ``score_fn``
        (e.g. PDMScore at the scenario's start); rows then carry no latency or failure fields.
    :param task: the rows' ``challenge`` field when ``evaluate_fn`` is set (default: the challenge).
    """

    planner_factory: Callable[[], AbstractPlanner]
    challenge: Union[Challenge, str]
    out_dir: Union[str, Path]
    workers: int = 1
    resume: bool = True
    overwrite: bool = False
    log_factory: Callable[[ScenarioSpec], ScenarioLog] = default_log_factory
    score_fn: ScoreFn = default_score_fn
    controller_factory: Optional[Callable[[], EgoController]] = None
    simulator_config: Optional[SimulatorConfig] = None
    run_config: Mapping[str, object] = field(default_factory=dict)
    progress: bool = True
    threads_per_worker: Optional[int] = 1
    evaluate_fn: Optional[EvaluateFn] = None
    task: Optional[str] = None

    def __post_init__(self) -> None:
        if int(self.workers) != self.workers or self.workers < 1:
            raise RunnerError(f"workers must be a positive integer, got {self.workers!r}")
        object.__setattr__(self, "workers", int(self.workers))
        object.__setattr__(self, "challenge", Challenge.parse(self.challenge))

    @property
    def simulator(self) -> SimulatorConfig:
        """:return: the simulator configuration of this run (``simulator_config`` with this run's challenge)."""
        return dataclasses.replace(self.simulator_config or SimulatorConfig(), challenge=Challenge.parse(self.challenge))

    @property
    def row_task(self) -> str:
        """:return: the rows' ``challenge`` field: ``task`` for an evaluation, else the challenge's name."""
        return self.task if self.evaluate_fn is not None and self.task else Challenge.parse(self.challenge).value

    def config(self) -> Dict[str, object]:
        """What the rows of this run depend on: the config hash's inputs (``scenario_id`` aside) and the owner file's.

        :return: a JSON-safe dict; its keys and values are the same for every release that must
            resume the folders of the ones before (a change here recomputes every stored row).
        """
        shared: Dict[str, object] = {
            "sim_version": SIM_VERSION,
            "simulator": repr(self.simulator),
            "planner": _describe(self.planner_factory),
            "controller": _describe(self.controller_factory) if self.controller_factory is not None else "default",
            "log_factory": _describe(self.log_factory),
            "score_fn": _describe(self.score_fn),
            "run_config": dict(self.run_config),
        }
        if self.evaluate_fn is not None:  # only then, so closed-loop rows keep their hashes
            shared["evaluate_fn"] = _describe(self.evaluate_fn)
        if Challenge.parse(self.challenge) == Challenge.CLOSED_LOOP_REACTIVE and self.evaluate_fn is None:
            shared["idm_agents_version"] = IDM_AGENTS_VERSION  # CLS-R rows only: the other challenges keep theirs
        return shared


def run_scenarios(
    specs: Sequence[Union[ScenarioSpec, Tuple[str, int]]],
    run: SimulationRun,
    planner: Optional[AbstractPlanner] = None,
) -> List[Dict[str, object]]:
    """Simulate a planner over scenarios and return one result row per scenario, in ``specs`` order.

    :param specs: scenarios as :class:`ScenarioSpec` or (type, seed) pairs; ids must be unique.
    :param run: the planner, challenge, folder and options.
    :param planner: a planner the caller already built with ``run.planner_factory`` (e.g. to check
        that it can be built before any scenario runs); used instead of building another one when
        ``run.workers == 1``. The config hash is still taken from ``planner_factory``.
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
    setup = _WorkerSetup(
        planner_factory=run.planner_factory,
        log_factory=run.log_factory,
        score_fn=run.score_fn,
        simulator_config=run.simulator,
        controller_factory=run.controller_factory,
        evaluate_fn=run.evaluate_fn,
        task=run.task if run.evaluate_fn is not None else None,
    )
    store = ResultsStore(run.out_dir)
    shared = run.config()
    hashes = {s.scenario_id: run_config_hash({**shared, "scenario_id": s.scenario_id}) for s in specs}

    kind = "task" if run.evaluate_fn is not None else "challenge"
    owner = RunOwner(f"planner={_planner_name(run.planner_factory)} {kind}={run.row_task}", shared)
    rows: Dict[str, Dict[str, object]] = {}
    # the job runner handles signals while the scenarios run; this covers the claim and the reads around it
    with interrupts.stop_on_signals(), store.claim(owner, hashes, overwrite=run.overwrite):
        try:
            todo: List[ScenarioSpec] = []
            for spec in specs:
                stored = store.read(spec.scenario_id, hashes[spec.scenario_id]) if run.resume and not run.overwrite else None
                if stored is not None and stored.get("status") != "error":  # errors are retried
                    rows[spec.scenario_id] = stored
                else:
                    todo.append(spec)

            def keep(result: JobResult[Dict[str, object]]) -> None:
                spec = todo[result.index]
                row = result.value if result.value is not None else _task_error_row(spec, setup, hashes[spec.scenario_id], result)
                rows[spec.scenario_id] = _finish(store, row)

            options = JobOptions(
                workers=run.workers,
                threads_per_worker=run.threads_per_worker,
                progress=run.progress,
                description=f"{'evaluate' if run.evaluate_fn else 'simulate'} {run.row_task}",
                done_before=len(specs) - len(todo),
            )
            worker = functools.partial(_Worker, setup, planner if run.workers == 1 else None)
            run_jobs(worker, [(spec, hashes[spec.scenario_id]) for spec in todo], options, on_result=keep)
        except KeyboardInterrupt as stop:  # RunInterrupted from a handler, or a plain Ctrl-C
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


def _task_error_row(spec: ScenarioSpec, setup: _WorkerSetup, chash: str, result: JobResult) -> Dict[str, object]:
    """:return: the error row of a scenario whose task failed outside the worker's own guard: its
    worker process died (the errors a worker catches are rows already)."""
    row = _empty_row(spec, setup.task or setup.simulator_config.challenge.value, chash)
    row.update(status="error", error=_tail(result.error or "the worker returned no row"))
    return row


def _finish(store: ResultsStore, row: Dict[str, object]) -> Dict[str, object]:
    """Store a row, return it as stored (JSON round trip, so reruns compare equal)."""
    store.write(row)
    stored = store.read(str(row["scenario_id"]))
    return stored if stored is not None else row


def strip_timings(row: Mapping[str, object]) -> Dict[str, object]:
    """:param row: a result row. :return: the row without its timing fields and digest (for comparing runs)."""
    return {k: v for k, v in row.items() if k not in TIMING_FIELDS and k != ROW_DIGEST_KEY}
