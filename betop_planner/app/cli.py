"""Command line: ``betop <command> [hydra-style overrides]``.

Commands
  simulate   run a planner over synthetic scenarios under a challenge; prints a per-type table,
             writes per-scenario JSON + CSV and the aggregate
  render     simulate one scenario and draw it (PNG for one iteration, GIF for the run)
  scenarios  list scenario types and suites
  pdm_score  PDMScore at every scenario's start (4 s LQR + bicycle against the logged agents,
             scored with PDM-Closed as the progress reference); per-scenario CSV + aggregate
  mine       the BeTop paper's Inter criterion over a scenario pool -> a mined scenario list
  evaluate   open-loop metrics of a checkpoint on a suite vs the constant-velocity baseline
  cache      build (or finish) a training feature cache: ``betop cache data.build.suite=train``
  train      build the cache if ``data.build`` names scenarios, then train BeTopNet
             (``config/training/default.yaml``; the same as ``python -m betop_planner.app.train``)

Overrides follow Hydra's syntax against the YAML files in ``config/`` (for example
``betop simulate planner=constant_velocity challenge=cls_r suite=mini workers=1``);
``betop <command> --cfg`` prints the composed config.

Exit status (``simulate``, ``pdm_score``; the others exit 0 or 2, ``mine`` also 130 / 143)
  0    every scenario ran (fallbacks inside a planner are counted in the table, not failures)
  1    the run finished but some scenarios failed (a row with status ``error`` or ``planner_failure``)
  2    nothing ran: a bad override, a planner that cannot be built, an output folder that cannot be
       written, holds another configuration's rows (``overwrite=true`` replaces them) or is being
       written by another live run; one line on stderr names the cause and no summary is written
  130  stopped by Ctrl-C (SIGINT), 143 by SIGTERM: the workers are stopped, every finished row is
       kept, the CSV and summary of what finished are written (``"partial": true`` in
       ``metrics_summary.json``) and one line on stderr says how to resume (the same command;
       resume is the default). A second Ctrl-C exits at once (rows stay, no summary).
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import shlex
import sys
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, Iterator, List, Optional, Sequence, Tuple, cast

from omegaconf import DictConfig, OmegaConf

from betop_planner.app.compose import ConfigError, compose
from betop_planner.common import interrupts
from betop_planner.common.interrupts import RunInterrupted
from betop_planner.planners.plan_sources import network_share

#: exit statuses (see the module docstring)
EXIT_OK, EXIT_SCENARIOS_FAILED, EXIT_USAGE = 0, 1, 2


def positive_int(value: object, name: str) -> int:
    """:param value: a config value. :param name: its key (for the message). :return: the value as an int.

    Refuses floats (``workers=1.5`` would otherwise run with 1), booleans, strings and values < 1."""
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ConfigError(f"{name} must be a positive integer, got {value!r}")
    return int(value)


#: the words a true / false option accepts (case-insensitive); Hydra parses true / false itself but
#: leaves ``no`` a string, which ``bool()`` would read as true
TRUE_WORDS, FALSE_WORDS = ("true", "yes"), ("false", "no")


def strict_bool(value: object, name: str) -> bool:
    """:param value: a config value. :param name: its key (for the message). :return: the value as a bool.

    Accepts booleans and the words true / false / yes / no; refuses anything else (``0``, ``1``,
    ``maybe``, null), so ``resume=no`` cannot mean resume."""
    if isinstance(value, bool):
        return value
    word = value.strip().lower() if isinstance(value, str) else None
    if word in TRUE_WORDS:
        return True
    if word in FALSE_WORDS:
        return False
    raise ConfigError(f"{name} must be true or false (or yes / no), got {value!r}")


def capped_workers(requested: int) -> int:
    """:param requested: ``workers`` as given. :return: it capped by the usable cores and memory (a note says so)."""
    from betop_planner.common.resources import cap_workers

    workers, note = cap_workers(requested)
    if note:
        print(f"note: {note}")
    return workers


def check_output_dir(path: Path, what: str = "output_dir", files: Sequence[str] = ()) -> Path:
    """Make sure results can be written to a folder before anything runs.

    A folder that is a file, cannot be created, is read-only or is full would otherwise fail at
    the first result, after the planner was built and a scenario simulated; so would a result
    file name taken by a folder.

    :param path: the folder (created when missing).
    :param what: the option that names it (for the message).
    :param files: names of the result files the run writes in it at the end.
    :return: the path.
    """
    from betop_planner.common.io import atomic_write_text

    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ConfigError(f"{what} '{path}' exists and is not a folder")
    for name in files:
        if (path / name).exists() and not (path / name).is_file():
            raise ConfigError(f"{what} holds '{path / name}' as a folder, not a file: the results cannot be written there; remove or rename it")
    probe = path / ".betop_write_probe"
    try:
        path.mkdir(parents=True, exist_ok=True)
        atomic_write_text(probe, "x" * 4096)  # a few KiB, so a (nearly) full disk shows here
        probe.unlink()
    except OSError as error:
        reason = error.strerror or type(error).__name__
        raise ConfigError(f"{what} '{path}' cannot be written: {reason}") from None
    return path


def build_planner_or_fail(cfg: DictConfig):
    """Build the configured planner once, before any scenario runs.

    :param cfg: config with a ``planner`` node.
    :return: the planner (reused by an in-process run).
    """
    try:
        return planner_factory(cfg)()
    except Exception as error:  # noqa: BLE001 - any cause is reported as one line, not a traceback
        text = " ".join(line.strip() for line in str(error).splitlines() if line.strip()) or type(error).__name__
        raise ConfigError(f"cannot build planner '{cfg.planner.name}': {text}") from None


def _one_line(text: object) -> str:
    lines = [line.strip() for line in str(text or "").strip().splitlines() if line.strip()]
    return lines[-1] if lines else ""


#: config keys that say where or how fast a run happens, not what it computes: left out of the
#: result rows' config hash, so that moving a results folder or changing workers reuses it
RUNTIME_KEYS = ("output_dir", "resume", "workers", "overwrite")


def result_config(cfg: DictConfig) -> Dict[str, object]:
    """:param cfg: a command's config. :return: what its results depend on (no :data:`RUNTIME_KEYS`)."""
    config = cast(Dict[str, object], OmegaConf.to_container(cfg, resolve=True))
    return {k: v for k, v in config.items() if k not in RUNTIME_KEYS}


#: overrides whose value is a comma-separated list, not a Hydra sweep
LIST_VALUED_KEYS = ("scenarios", "scenario")
#: `betop evaluate` keys that change how it runs, not its numbers (left out of the card's heading);
#: the checkpoint is the card's own
EVALUATE_RUNTIME_KEYS = ("checkpoint", "cache_dir", "workers", "num_threads", "batch_size", "card")


def quote_list_override(override: str) -> str:
    """Quote ``scenarios=a:1,b:2`` so Hydra reads one string rather than a multirun sweep.

    :param override: one command-line override.
    :return: the override, its value quoted when it is a list-valued key.
    """
    key, sep, value = override.partition("=")
    if sep and key.lstrip("+~") in LIST_VALUED_KEYS and value and value[0] not in "'\"":
        return f"{key}='{value}'"
    return override


#: repeated scenarios named in the note about them
_NAMED_REPEATS = 5


def scenario_specs(cfg: DictConfig) -> Tuple[str, List[Tuple[str, int]]]:
    """:param cfg: a config with `scenarios` or `suite`. :return: (label, [(type, seed), ...]).

    A list that names a scenario twice (``cut_in:1,cut_in:1-2``, or a suite and one of its
    scenarios) runs it once; a note names the repeats."""
    from betop_planner.scenarios.suites import parse_scenario_list, suite

    if cfg.get("scenarios"):
        specs, repeated = parse_scenario_list(str(cfg.scenarios))
        if repeated:
            named = ", ".join(f"{t}:{s}" for t, s in repeated[:_NAMED_REPEATS]) + (", ..." if len(repeated) > _NAMED_REPEATS else "")
            print(f"note: scenarios names {len(repeated)} scenarios more than once ({named}); each runs once")
        return "custom", specs
    return str(cfg.suite), suite(str(cfg.suite))


def planner_factory(cfg: DictConfig):
    """:param cfg: config with a `planner` node (name, params). :return: picklable zero-arg planner factory."""
    from betop_planner.planners.registry import build_planner

    params = cast(Dict[str, Any], OmegaConf.to_container(cfg.planner.get("params", {}), resolve=True) or {})
    return functools.partial(build_planner, str(cfg.planner.name), **params)


def controller_factory(name: str):
    """:param name: two_stage or perfect_tracking. :return: picklable zero-arg controller factory."""
    from betop_planner.control.controller import PerfectTrackingController, TwoStageController

    choices = {"two_stage": TwoStageController, "perfect_tracking": PerfectTrackingController}
    if name not in choices:
        raise ValueError(f"unknown controller '{name}'; choose one of {sorted(choices)}")
    return choices[name]


def format_table(rows: List[Dict[str, object]], columns: Dict[str, str]) -> str:
    """Per-type means and an overall row of the given metric columns.

    :param rows: per-scenario result rows (need 'scenario_type').
    :param columns: metric key -> column header, in display order.
    :return: a plain-text table.
    """
    import numpy as np

    by_type: Dict[str, List[Dict[str, object]]] = {}
    for r in rows:
        by_type.setdefault(str(r.get("scenario_type", "?")), []).append(r)
    header = ["type", "n", "failed"] + list(columns.values())
    lines = []

    def summarise(name: str, group: List[Dict[str, Any]]) -> List[str]:
        vals = []
        for c in columns:
            xs = [float(r[c]) for r in group if r.get(c) is not None and r.get(c) == r.get(c)]
            vals.append(f"{np.mean(xs):.3f}" if xs else "-")
        failed = sum(1 for r in group if r.get("status") not in (None, "ok"))
        return [name, str(len(group)), str(failed)] + vals

    for t in sorted(by_type):
        lines.append(summarise(t, by_type[t]))
    lines.append(summarise("ALL", rows))
    widths = [max(len(header[i]), *(len(row[i]) for row in lines)) for i in range(len(header))]
    fmt = "  ".join("{:<%d}" % w for w in widths)
    out = [fmt.format(*header), fmt.format(*["-" * w for w in widths])]
    out += [fmt.format(*row) for row in lines[:-1]] + [fmt.format(*["-" * w for w in widths]), fmt.format(*lines[-1])]
    return "\n".join(out)


#: the flat rows' column of the share of executed steps driven by the network's own plans
NETWORK_SHARE = "network_plan_share"

#: runner row keys carried into the results files besides the metrics
KEPT_RUN_FIELDS = ("seed", "status", "failure", "error", "planner_fallbacks", "latency_p50_ms", "latency_p95_ms")


def flatten_rows(rows: List[Dict[str, Any]]) -> List[Dict[str, object]]:
    """Runner rows -> flat metric rows; a scenario that errored scores 0 (it is counted, not dropped).

    :param rows: rows of :func:`betop_planner.sim.runner.run_scenarios` (metrics nested).
    :return: rows keyed as :mod:`betop_planner.metrics.report` expects, metric keys at top level.
    """
    flat = []
    for r in rows:
        out: Dict[str, object] = {
            "scenario": r["scenario_id"],
            "scenario_type": r["scenario_type"],
            "planner_name": r.get("planner"),
            "challenge": r.get("challenge"),
        }
        out.update({k: r.get(k) for k in KEPT_RUN_FIELDS})
        out.update(r.get("metrics") or {})
        if isinstance(r.get("plan_sources"), dict):  # BeTop planners: the share of steps the network's plans drove
            out[NETWORK_SHARE] = network_share(r["plan_sources"])
        if r.get("status") == "error":
            out["score"] = 0.0
        flat.append(out)
    return flat


def summary_fields(rows: List[Dict[str, Any]]) -> Dict[str, object]:
    """Top-level fields of a run's summary besides the aggregate.

    :param rows: runner rows.
    :return: ``plan_sources`` (the share of executed steps by source over the whole run) where
        the planner reports them; in the interactive closed loop ``ego_passed_first`` (the share
        of scenarios with a conflict zone shared with a key agent where ego's front reached it
        first) and ``ego_passed_first_scenarios`` (how many such scenarios).
    """
    from betop_planner.metrics.report import plan_source_shares

    out: Dict[str, object] = {}
    shares = plan_source_shares([r["plan_sources"] for r in rows if isinstance(r.get("plan_sources"), dict)])
    if shares is not None:
        out["plan_sources"] = shares
    first = [float(r["ego_passed_first"]) for r in rows if r.get("ego_passed_first") is not None]
    if first:
        out.update(ego_passed_first=sum(first) / len(first), ego_passed_first_scenarios=len(first))
    return out


def cmd_simulate(overrides: Sequence[str]) -> int:
    """:param overrides: Hydra overrides for simulate.yaml. :return: exit code."""
    from betop_planner.history import Challenge
    from betop_planner.metrics import aggregate, write_results
    from betop_planner.sim.runner import SimulationRun, run_scenarios

    cfg = compose("simulate", overrides)
    challenge = Challenge.parse(str(cfg.challenge))
    resume, overwrite = strict_bool(cfg.resume, "resume"), strict_bool(cfg.overwrite, "overwrite")
    workers = capped_workers(positive_int(cfg.workers, "workers"))
    label, specs = scenario_specs(cfg)
    out_dir = check_output_dir(Path(str(cfg.output_dir)), files=_result_files())
    controller = controller_factory(str(cfg.controller))
    planner = build_planner_or_fail(cfg)
    run = f"planner={cfg.planner.name} challenge={challenge.value}"
    print(f"betop simulate: {run} scenarios={label} ({len(specs)}) workers={workers} -> {out_dir}")
    with _own_folder(out_dir, f"betop simulate {run}", overwrite):
        try:
            simulation = SimulationRun(
                planner_factory=planner_factory(cfg),
                challenge=challenge,
                out_dir=out_dir,
                workers=workers,
                resume=resume,
                overwrite=overwrite,
                controller_factory=controller,
                run_config=result_config(cfg),
            )
            rows = run_scenarios(specs, simulation, planner=planner if workers == 1 else None)
        except RunInterrupted as stop:
            stop.note = _write_partial(stop, out_dir)
            raise
        del planner  # the pool workers hold their own
        flat = flatten_rows(rows)
        csv_path, json_path = write_results(flat, out_dir, extra=summary_fields(rows))
    summary = aggregate(flat)
    kind = "open_loop" if challenge == Challenge.OPEN_LOOP else "closed_loop"
    columns = {k: v for k, v in TABLE_COLUMNS[kind].items() if any(k in r for r in flat)}
    print(format_table(flat, columns))
    print("  " + ", ".join(f"{v} = {k}" for k, v in columns.items() if k != v))
    fell_back = [r for r in flat if r.get("planner_fallbacks")]
    if fell_back:
        print(f"  {len(fell_back)} scenarios had planner fallbacks (brakes instead of plans), e.g. {fell_back[0]['scenario']}")
    errors = [r for r in flat if r.get("status") == "error"]
    for r in errors[:5]:
        print(f"  error in {r['scenario']}: {_one_line(r.get('error'))}")
    print(f"overall score {summary['score']:.4f} over {len(flat)} scenarios; results: {csv_path} , {json_path}")
    return _exit_status("simulate", flat)


def _result_files() -> Tuple[str, str]:
    """:return: the names of the CSV and the summary a run writes in its folder at the end."""
    from betop_planner.metrics.report import RESULTS_CSV, RESULTS_JSON

    return RESULTS_CSV, RESULTS_JSON


@contextlib.contextmanager
def _own_folder(out_dir: Path, label: str, overwrite: bool) -> Iterator[None]:
    """Hold the output folder's lock for the whole command (the run and the summary after it).

    :param out_dir: the folder.
    :param label: this command (for the message another run gets).
    :param overwrite: the old summary goes too (it described the rows being replaced).
    """
    from betop_planner.sim.results_store import folder_lock

    with folder_lock(out_dir, label):
        if overwrite:
            for name in _result_files():
                (out_dir / name).unlink(missing_ok=True)
        yield


def _write_partial(stop: RunInterrupted, out_dir: Path) -> str:
    """Write the CSV and summary of the rows a stopped run finished, marked partial.

    :param stop: the interrupt, carrying the finished rows.
    :param out_dir: the run's folder.
    :return: what was written, for the message.
    """
    from betop_planner.metrics import write_results

    if not stop.rows:
        return "no summary written"
    try:
        rows = [dict(r) for r in stop.rows]
        csv_path, json_path = write_results(flatten_rows(rows), out_dir, num_planned=stop.planned, extra=summary_fields(rows))
    except (OSError, ValueError) as error:  # the stop is what gets reported; the rows are stored anyway
        return f"the partial summary could not be written ({_one_line_error(error)})"
    return f"partial results: {csv_path} , {json_path}"


#: keys left out of the resume hint: given again, they would start the run over
_RESTARTING_KEYS = ("resume", "overwrite")


def resume_command(command: str, overrides: Sequence[str]) -> str:
    """The command that resumes a stopped run: the same overrides, less those that start it over.

    :param command: e.g. ``simulate``.
    :param overrides: the overrides as given (list values possibly quoted by :func:`quote_list_override`).
    :return: a shell command line.
    """
    words = ["betop", command]
    for override in overrides:
        key, sep, value = override.partition("=")
        if sep and key.lstrip("+~") in _RESTARTING_KEYS:
            continue
        if sep and len(value) >= 2 and value[0] == value[-1] and value[0] in "'\"":
            value = value[1:-1]  # the quotes Hydra needed; shlex adds what the shell needs
        words.append(shlex.quote(f"{key}{sep}{value}"))
    return " ".join(words)


def _stop_line(command: str, stop: RunInterrupted, overrides: Sequence[str]) -> str:
    """:return: the one line a stopped command prints: what finished, what was written, how to resume."""
    done = f"after {len(stop.rows)} of {stop.planned} scenarios (their rows are kept)" if stop.planned else "before any scenario ran"
    note = f"; {stop.note}" if stop.note else ""
    hint = resume_command(command, overrides)
    return f"betop {command}: stopped by {stop.signal_name} {done}{note}; to resume, run the same command again: {hint}"


def _exit_status(command: str, flat: List[Dict[str, object]]) -> int:
    """:return: 0 when every scenario ran, else 1 with one line on stderr saying how many did not."""
    failed = [r for r in flat if r.get("status") != "ok"]
    if not failed:
        return EXIT_OK
    kinds = sorted({str(r.get("status")) for r in failed})
    print(f"betop {command}: {len(failed)} of {len(flat)} scenarios failed ({', '.join(kinds)}), e.g. {failed[0]['scenario']}", file=sys.stderr)
    return EXIT_SCENARIOS_FAILED


#: table columns per challenge kind, with the short header each gets (nuPlan's metric names in files)
TABLE_COLUMNS = {
    "closed_loop": {
        "score": "score",
        "no_ego_at_fault_collisions": "NC",
        "drivable_area_compliance": "DAC",
        "driving_direction_compliance": "DDC",
        "ego_is_making_progress": "MP",
        "ego_progress_along_expert_route": "EP",
        "time_to_collision_within_bound": "TTC",
        "speed_limit_compliance": "SLC",
        "ego_is_comfortable": "C",
        NETWORK_SHARE: "net",
        "latency_p50_ms": "p50_ms",
    },
    "open_loop": {
        "score": "score",
        "planner_expert_average_l2_error_within_bound": "ADE",
        "planner_expert_final_l2_error_within_bound": "FDE",
        "planner_miss_rate_within_bound": "MR",
        "planner_expert_average_heading_error_within_bound": "AHE",
        "planner_expert_final_heading_error_within_bound": "FHE",
        "latency_p50_ms": "p50_ms",
    },
}


def cmd_render(overrides: Sequence[str]) -> int:
    """:param overrides: Hydra overrides for render.yaml. :return: exit code."""
    from betop_planner.history import Challenge
    from betop_planner.scenarios.generator import generate
    from betop_planner.scenarios.suites import parse_scenarios
    from betop_planner.sim.engine import simulate
    from betop_planner.viz.overlays import OverlayRecorder
    from betop_planner.viz.render import render_history_gif, render_scene

    cfg = compose("render", overrides)
    specs = parse_scenarios(str(cfg.scenario))
    if len(specs) != 1:
        raise ValueError(f"render takes exactly one scenario (type:seed), got {len(specs)} from '{cfg.scenario}'")
    log = generate(*specs[0])
    challenge = Challenge.parse(str(cfg.challenge))
    planner = build_planner_or_fail(cfg)
    recorder = None
    if not getattr(planner, "requires_scenario", False):  # the oracle takes the log itself: nothing to record
        planner = recorder = OverlayRecorder(planner, log.agents.num_agents)
    history = simulate(log, planner, challenge, controller=controller_factory(str(cfg.controller))())
    overlays = recorder.overlays if recorder is not None else {}
    out = Path(str(cfg.output))
    out.parent.mkdir(parents=True, exist_ok=True)
    if cfg.iteration is None:
        render_history_gif(history, out, every=int(cfg.every), overlays=overlays)
    else:
        it = int(cfg.iteration)
        scene = history.scene_at(it)
        plan = history.trajectories[min(it, len(history.trajectories) - 1)]
        render_scene(scene, plan=plan, extra=overlays.get(it), path=out.with_suffix(".png"))
        out = out.with_suffix(".png")
    print(f"wrote {out}" + (f" (run failed: {history.failure})" if history.failure else ""))
    return 0


def cmd_scenarios(overrides: Sequence[str]) -> int:
    """:param overrides: unused. :return: exit code."""
    from betop_planner.scenarios.catalog import SCENARIO_TYPES
    from betop_planner.scenarios.suites import MINED_SUITES, SUITES, SuiteError, suite

    print("scenario types:")
    for name in SCENARIO_TYPES:
        print(f"  {name}")
    print("suites:")
    for name in SUITES:
        print(f"  {name:<10} {len(suite(name))} scenarios")
    for name, path in MINED_SUITES.items():
        try:
            print(f"  {name:<10} {len(suite(name))} scenarios (mined list {path.name})")
        except SuiteError as error:
            print(f"  {name:<10} unavailable: {error}")
    return 0


@dataclass(frozen=True)
class _RunOptions:
    """How a PDMScore run goes (checked once per command, before anything runs).

    :param workers: processes (capped).
    :param resume: reuse stored rows.
    :param overwrite: replace another configuration's rows.
    """

    workers: int
    resume: bool
    overwrite: bool

    @staticmethod
    def of(cfg: DictConfig) -> "_RunOptions":
        """:param cfg: config with ``workers``, ``resume`` and ``overwrite``. :return: the checked options."""
        resume, overwrite = strict_bool(cfg.resume, "resume"), strict_bool(cfg.get("overwrite", False), "overwrite")
        return _RunOptions(capped_workers(positive_int(cfg.workers, "workers")), resume, overwrite)


def _evaluate_pdm_scores(cfg: DictConfig, planner_cfg: DictConfig, specs, out_dir: Path, options: _RunOptions) -> List[Dict[str, Any]]:
    """PDMScore rows of one planner through the scenario runner (process pool, resumable rows).

    :param cfg: config with ``version``.
    :param planner_cfg: a planner node (name, params).
    :param specs: (type, seed) pairs.
    :param out_dir: folder of the per-scenario rows and the CSV.
    :param options: workers, resume, overwrite.
    :return: flat rows (sub-scores as columns).
    """
    from betop_planner.evaluation.pdm_score import PDMScoreVersion, pdm_score_log
    from betop_planner.metrics import write_results
    from betop_planner.sim.runner import SimulationRun, run_scenarios

    version = PDMScoreVersion.parse(str(cfg.version))
    workers = options.workers
    check_output_dir(out_dir, files=_result_files())
    planner_cfg_node = OmegaConf.create({"planner": planner_cfg})
    planner = build_planner_or_fail(planner_cfg_node)
    with _own_folder(out_dir, f"betop pdm_score planner={planner_cfg.name} version={version.value}", options.overwrite):
        try:
            simulation = SimulationRun(
                planner_factory=planner_factory(planner_cfg_node),
                challenge="cls_nr",  # unused by the evaluation; kept for the row layout
                out_dir=out_dir,
                workers=workers,
                resume=options.resume,
                overwrite=options.overwrite,
                evaluate_fn=functools.partial(pdm_score_log, version=version),
                task=f"pdm_score_{version.value}",
                run_config={"planner": OmegaConf.to_container(planner_cfg, resolve=True), "version": version.value},
            )
            rows = run_scenarios(specs, simulation, planner=planner if workers == 1 else None)
        except RunInterrupted as stop:
            stop.note = _write_partial(stop, out_dir)
            raise
        flat = flatten_rows(rows)
        write_results(flat, out_dir)
    return flat


def cmd_pdm_score(overrides: Sequence[str]) -> int:
    """:param overrides: Hydra overrides for pdm_score.yaml. :return: exit code."""
    from betop_planner.metrics import aggregate

    cfg = compose("pdm_score", overrides)
    options = _RunOptions.of(cfg)
    label, specs = scenario_specs(cfg)
    out_dir = Path(str(cfg.output_dir))
    print(f"betop pdm_score: planner={cfg.planner.name} version={cfg.version} scenarios={label} ({len(specs)}) -> {out_dir}")
    flat = _evaluate_pdm_scores(cfg, cfg.planner, specs, out_dir, options)
    print(format_table(flat, PDM_SCORE_COLUMNS))
    errors = [r for r in flat if r.get("status") == "error"]
    for r in errors[:5]:
        print(f"  error in {r['scenario']}: {_one_line(r.get('error'))}")
    print(f"PDMScore {aggregate(flat)['score']:.4f} over {len(flat)} scenarios; results: {out_dir}")
    return _exit_status("pdm_score", flat)


def cmd_mine(overrides: Sequence[str]) -> int:
    """:param overrides: Hydra overrides for mine.yaml. :return: exit code."""
    from betop_planner.evaluation.inter_mining import select_inter, write_mined

    cfg = compose("mine", overrides)
    options = _RunOptions.of(cfg)
    label, specs = scenario_specs(cfg)
    out_dir = Path(str(cfg.output_dir))
    print(f"betop mine: scenarios={label} ({len(specs)}) version={cfg.version} gamma={cfg.gamma} -> {cfg.out}")
    gamma = float(cfg.gamma)
    scores: Dict[str, Dict[Any, float]] = {}
    candidates = list(specs)
    for role, name in (("cav", "constant_acceleration"), ("expert", "log_replay")):
        flat = _evaluate_pdm_scores(cfg, OmegaConf.create({"name": name, "params": {}}), candidates, out_dir / name, options)
        bad = [r["scenario"] for r in flat if r.get("status") == "error"]
        if bad:
            raise ValueError(f"PDMScore of {name} failed on {len(bad)} scenarios, e.g. {bad[0]}; see {out_dir / name}")
        scores[role] = {(str(r["scenario_type"]), int(r["seed"])): float(r["score"]) for r in flat}
        if role == "cav":  # the criterion is a conjunction: the expert only matters where CAV fails
            candidates = [key for key in candidates if scores["cav"][tuple(key)] < gamma]
            print(f"  {len(candidates)} of {len(specs)} scenarios fail constant acceleration (< {gamma}); scoring the expert there")
    cav = {key: scores["cav"][key] for key in scores["expert"]}
    mined = select_inter(cav, scores["expert"], gamma)
    path = write_mined(str(cfg.out), mined, str(cfg.version), gamma, cav, scores["expert"], num_candidates=len(specs))
    counts: Dict[str, int] = {}
    for t, _ in mined:
        counts[t] = counts.get(t, 0) + 1
    print(f"mined {len(mined)} of {len(specs)} scenarios -> {path}")
    for t, n in sorted(counts.items()):
        print(f"  {t:<28} {n}")
    return 0


def cmd_cache(overrides: Sequence[str]) -> int:
    """Build or resume ``data.cache_dir`` from ``data.build`` (training config).

    :param overrides: Hydra overrides of ``config/training/default.yaml``.
    :return: exit code.
    """
    from betop_planner.app.wiring import build_cache_from_config
    from betop_planner.training.trainer import _plain

    cfg = _plain(compose("training/default", overrides))
    build = dict(cfg.get("data", {}).get("build") or {})
    if "workers" in build:
        positive_int(build["workers"], "data.build.workers")
    manifest = build_cache_from_config(cfg)
    failed = manifest.get("num_failed", 0)
    print(f"cache {cfg['data']['cache_dir']}: {manifest.get('num_samples')} samples in {manifest.get('num_shards')} shards, {failed} failed samples")
    return 0


def cmd_evaluate(overrides: Sequence[str]) -> int:
    """:param overrides: Hydra overrides for evaluate.yaml. :return: exit code."""
    import torch

    from betop_planner.app.wiring import build_cache_from_config
    from betop_planner.model.checkpoint import read_checkpoint, write_model_card
    from betop_planner.planners.betop.shipped import resolve_checkpoint
    from betop_planner.training.trainer import constant_velocity_metrics, evaluate

    cfg = compose("evaluate", overrides)
    checkpoint = resolve_checkpoint(str(cfg.checkpoint))
    label, specs = scenario_specs(cfg)
    if cfg.num_threads:
        torch.set_num_threads(int(cfg.num_threads))
    # the sizes the model was trained with (the cache summary in its data summary), paper sizes otherwise
    payload: Dict[str, Any] = read_checkpoint(checkpoint)
    spec = dict(dict(payload.get("data_summary", {})).get("train_feature_spec", {}) or {})
    spec.pop("version", None)
    build = {
        "scenarios": specs,
        "sample_every": int(cfg.sample_every),
        "scenarios_per_shard": int(cfg.scenarios_per_shard),
        "workers": int(cfg.workers),
    }
    manifest = build_cache_from_config({"data": {"cache_dir": str(cfg.cache_dir), "build": build}, "spec": spec})
    kwargs: Dict[str, Any] = {"fde_step": int(cfg.fde_step), "miss_threshold": float(cfg.miss_threshold)}
    model = evaluate(checkpoint, Path(str(cfg.cache_dir)), batch_size=int(cfg.batch_size), **kwargs)
    baseline = constant_velocity_metrics(Path(str(cfg.cache_dir)), **kwargs)
    print(
        f"betop evaluate: {checkpoint} on {label} ({len(specs)} scenarios, {int(model['num_samples'])} samples, "
        f"{manifest.get('num_failed', 0)} failed)"
    )
    print(f"  {'metric':<24} {'model':>9} {'const. vel.':>11}")
    for key in sorted(model):
        if key != "num_samples":
            cv = baseline.get(key, float("nan"))
            print(f"  {key:<24} {model[key]:>9.4f} {'–' if cv != cv else f'{cv:.4f}':>11}")
    if bool(cfg.card):
        # the heading names what the numbers depend on, not where the cache lives or how many workers ran
        command = " ".join(["betop evaluate"] + [o for o in overrides if o.split("=", 1)[0].lstrip("+~") not in EVALUATE_RUNTIME_KEYS])
        section = {f"{k} ({label})": v for k, v in model.items()}
        section.update({f"constant velocity {k} ({label})": v for k, v in baseline.items() if v == v and k != "num_samples"})
        card = write_model_card(checkpoint, extra_sections={f"Test metrics: `{command}`": section})
        print(f"  written to the model card {card}")
    return 0


def cmd_train(overrides: Sequence[str]) -> int:
    """Train BeTopNet (building the cache first when ``data.build`` names scenarios).

    :param overrides: Hydra overrides of ``config/training/default.yaml``.
    :return: exit code.
    """
    from betop_planner.app.train import main as train_main

    train_main(list(overrides), command="betop train " + " ".join(overrides))
    return 0


#: PDMScore table columns (pdm_score_log's sub-scores)
PDM_SCORE_COLUMNS = {"score": "PDMS", "nc": "NC", "dac": "DAC", "ddc": "DDC", "ttc": "TTC", "c": "C", "ep": "EP"}

#: the commands that run scenarios through the runner: a stop signal keeps their rows (exit 130 / 143)
INTERRUPTIBLE_COMMANDS = ("simulate", "pdm_score", "mine")

COMMANDS = {
    "simulate": cmd_simulate,
    "pdm_score": cmd_pdm_score,
    "mine": cmd_mine,
    "evaluate": cmd_evaluate,
    "render": cmd_render,
    "scenarios": cmd_scenarios,
    "cache": cmd_cache,
    "train": cmd_train,
}


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Entry point of the ``betop`` command.

    :param argv: arguments (defaults to sys.argv[1:]).
    :return: exit code.
    """
    parser = argparse.ArgumentParser(prog="betop", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("command", nargs="?", default="simulate", choices=sorted(COMMANDS))
    parser.add_argument("overrides", nargs="*", help="Hydra-style overrides, e.g. planner=idm suite=mini")
    parser.add_argument("--cfg", action="store_true", help="print the composed config and exit")
    args = parser.parse_intermixed_args(argv)
    args.overrides = [quote_list_override(o) for o in args.overrides]
    previous_format = warnings.formatwarning
    # one line per warning (e.g. a result row that is recomputed because it was edited)
    warnings.formatwarning = _format_warning
    # the commands that run scenarios stop cleanly on the first Ctrl-C / SIGTERM and at once on a second
    stops = interrupts.stop_on_signals() if args.command in INTERRUPTIBLE_COMMANDS and not args.cfg else contextlib.nullcontext()
    try:
        with stops:
            try:
                if args.cfg and args.command in ("simulate", "render", "pdm_score", "mine", "evaluate", "cache", "train"):
                    name = "training/default" if args.command in ("cache", "train") else args.command
                    print(OmegaConf.to_yaml(compose(name, args.overrides)))
                    return EXIT_OK
                return COMMANDS[args.command](args.overrides)
            except (ValueError, KeyError, OSError) as exc:
                print(f"betop {args.command}: error: {_one_line_error(exc)}", file=sys.stderr)
                return EXIT_USAGE
            except RunInterrupted as stop:
                print(_stop_line(args.command, stop, args.overrides), file=sys.stderr)
                return stop.exit_status
    finally:
        warnings.formatwarning = previous_format


def _format_warning(message, category, filename, lineno, line=None) -> str:  # noqa: ANN001 - warnings' signature
    return f"warning: {message}\n"


def _one_line_error(exc: BaseException) -> str:
    if isinstance(exc, KeyError):
        return f"missing key {exc}"
    if isinstance(exc, OSError) and exc.strerror:
        return f"{exc.strerror}: {exc.filename}" if exc.filename else exc.strerror
    return " ".join(line.strip() for line in str(exc).splitlines() if line.strip())


if __name__ == "__main__":
    sys.exit(main())
