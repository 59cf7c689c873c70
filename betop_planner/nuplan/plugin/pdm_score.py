"""PDMScore and Test14-Inter mining over the scenarios of a nuPlan scenario builder + filter.

``python -m betop_planner.nuplan.plugin.pdm_score [mode=score|mine] planner=NAME [planner.FIELD=VALUE ...]
version=v1.0|v1.1 output_dir=DIR workers=N [gamma=0.1] [filter_name=NAME] [resume=true]
scenario_builder=... scenario_filter=... [any other override of nuPlan's simulation config]``

Per scenario (one implementation, the core's): the nuPlan scenario becomes a short core
:class:`~betop_planner.scene.ScenarioLog` around iteration 0 (the one nuPlan -> log converter,
:func:`betop_planner.nuplan.plugin.scenario_log.scenario_to_log` with :data:`PDM_LOG_CONFIG`: 2 s of
logged past, the present, 8 s of logged future; the map is a fixed-radius region around ego from a
:class:`~betop_planner.nuplan.plugin.map_api.RoadMapCache` shared by a worker's scenarios),
and :func:`betop_planner.evaluation.pdm_score.pdm_score_log` plans once, tracks 4 s with the LQR +
kinematic bicycle against the logged (non-reactive) agents and scores with the core PDM scorer,
PDM-Closed as the progress reference. ``planner`` is a core registry name (``pdm_closed``,
``betop``, ``betop_pdm``, ``constant_acceleration``, ``log_replay``, ...); ``planner.FIELD`` are its
config fields (``planner.checkpoint=...`` for the learned planners; default: the core config's).

Outputs (written atomically after every scenario, so an interrupted run resumes where it stopped;
rows that hold an error are scored again):

- ``score``: ``DIR/pdm_score_<planner>_<version>.csv``, one row per scenario token with nc, dac,
  ddc, ttc, c, ep, score;
- ``mine``: the two score tables of ``constant_acceleration`` and ``log_replay``, then the BeTop
  criterion (:func:`betop_planner.evaluation.inter_mining.select_inter`) written as a nuPlan
  scenario filter ``DIR/scenario_filter/<filter_name>.yaml``; run it with
  ``hydra.searchpath=[pkg://nuplan.planning.script.config.common,pkg://nuplan.planning.script.experiments,file://DIR]
  scenario_filter=<filter_name>``. A scenario whose CAV or expert row holds an error is not mined.

A filter naming scenario tokens that the builder does not return is an error naming them (the
devkit's own builder drops unknown tokens silently). Traffic lights: the converted log holds the
logged status of every step.
"""

from __future__ import annotations

import csv
import functools
import io
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple, Union

import numpy as np
from nuplan.planning.scenario_builder.abstract_scenario import AbstractScenario
from nuplan.planning.scenario_builder.scenario_filter import ScenarioFilter

from betop_planner.common.io import atomic_write_text
from betop_planner.common.jobs import JobOptions, JobResult, run_jobs
from betop_planner.evaluation.inter_mining import GAMMA, is_inter, select_inter
from betop_planner.evaluation.pdm_score import SUB_SCORES, PDMScoreVersion, pdm_score_log
from betop_planner.nuplan.plugin.map_api import DEFAULT_RADIUS, RoadMapCache
from betop_planner.nuplan.plugin.scenario_log import ScenarioLogConfig, scenario_to_log
from betop_planner.planners.interface import AbstractPlanner
from betop_planner.planners.registry import build_planner

CSV_COLUMNS = ("token", "log_name", "scenario_type", "planner", "version") + SUB_SCORES + ("error",)
CAV_PLANNER = "constant_acceleration"
EXPERT_PLANNER = "log_replay"
DEFAULT_FILTER_NAME = "test14_inter_mined"
MODES = ("score", "mine")
#: keys the entry point reads itself; every other ``key=value`` goes to nuPlan's Hydra config
OWN_KEYS = ("mode", "planner", "version", "output_dir", "workers", "gamma", "filter_name", "resume", "map_radius")
NUPLAN_CONFIG_MODULE = "nuplan.planning.script.config.simulation"
NUPLAN_CONFIG_NAME = "default_simulation"
#: default_simulation.yaml's own search path (an override of hydra.searchpath replaces it)
NUPLAN_SEARCH_PATH = ("pkg://nuplan.planning.script.config.common", "pkg://nuplan.planning.script.experiments")


class NuPlanScoringError(ValueError):
    """Bad arguments, unknown scenario tokens, or a scenario that cannot become a core log."""


#: the log PDMScore needs: iteration 0 with the 2 s of logged past and 8 s of logged future
#: (log replay's horizon, past the scorer's 4 s + TTC)
PDM_LOG_CONFIG = ScenarioLogConfig(max_iterations=1)


# ---------------------------------------------------------------------------------------- scoring
def score_scenario(
    scenario: AbstractScenario,
    planner: AbstractPlanner,
    version: Union[PDMScoreVersion, str] = PDMScoreVersion.V1_0,
    map_radius: float = DEFAULT_RADIUS,
    maps: Optional[RoadMapCache] = None,
) -> Dict[str, object]:
    """PDMScore of a core planner on one nuPlan scenario (a failure scores 0 with the error in the row).

    :param scenario: nuPlan scenario.
    :param planner: core planner (initialised here, per scenario).
    :param version: PDMScore version.
    :param map_radius: [m] map region radius.
    :param maps: region cache.
    :return: a row with :data:`CSV_COLUMNS`.
    """
    version = PDMScoreVersion.parse(version)
    row = _row_of(scenario, planner.name(), version)
    try:
        log = scenario_to_log(scenario, PDM_LOG_CONFIG, maps if maps is not None else RoadMapCache(radius=map_radius))
        row.update(pdm_score_log(log, planner, version))
    except Exception as error:  # noqa: BLE001 - one bad scenario must not stop the batch (the core's rule)
        _fail(row, error)
    return row


def _row_of(scenario: AbstractScenario, planner_name: str, version: PDMScoreVersion) -> Dict[str, object]:
    """:return: a score row's identity fields, no error yet."""
    return {
        "token": scenario.token,
        "log_name": scenario.log_name,
        "scenario_type": scenario.scenario_type,
        "planner": planner_name,
        "version": version.value,
        "error": "",
    }


def _fail(row: Dict[str, object], error: BaseException) -> Dict[str, object]:
    """A failed scenario scores 0 on every sub-score, with the error in the row. :return: the row."""
    row.update({k: 0.0 for k in SUB_SCORES})
    row["error"] = f"{type(error).__name__}: {error}"
    return row


def read_rows(path: Union[str, Path]) -> List[Dict[str, object]]:
    """:param path: a CSV written by :func:`write_rows` (missing: no rows). :return: its rows, scores as floats."""
    path = Path(path)
    if not path.is_file():
        return []
    with path.open(newline="") as f:
        rows: List[Dict[str, object]] = []
        for raw in csv.DictReader(f):
            row: Dict[str, object] = dict(raw)
            for key in SUB_SCORES:
                row[key] = float(raw[key])
            rows.append(row)
    return rows


def write_rows(rows: Sequence[Mapping[str, object]], path: Union[str, Path]) -> Path:
    """:param rows: score rows. :param path: CSV file, written atomically. :return: the path."""
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(CSV_COLUMNS), extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow(row)
    return atomic_write_text(path, buf.getvalue())


@dataclass(frozen=True)
class _ScorerSetup:
    """What a worker needs to build its planner (picklable: a pool worker builds its own).

    :param planner_name: core registry name.
    :param planner_params: its config fields.
    :param version: PDMScore version.
    :param map_radius: [m] map region radius.
    """

    planner_name: str
    planner_params: Dict[str, Any] = field(default_factory=dict)
    version: PDMScoreVersion = PDMScoreVersion.V1_0
    map_radius: float = DEFAULT_RADIUS


class _Scorer:
    """The job runner's worker: one planner and one map region cache for all the scenarios of a process
    (a learned planner loads its model once per worker)."""

    def __init__(self, setup: _ScorerSetup, planner: Optional[AbstractPlanner] = None) -> None:
        self.setup = setup
        self.planner = planner if planner is not None else build_planner(setup.planner_name, **setup.planner_params)
        self.maps = RoadMapCache(radius=setup.map_radius)

    def __call__(self, scenario: AbstractScenario) -> Dict[str, object]:
        """:param scenario: nuPlan scenario. :return: its score row."""
        return score_scenario(scenario, self.planner, self.setup.version, self.setup.map_radius, self.maps)


def csv_path(output_dir: Union[str, Path], planner_name: str, version: Union[PDMScoreVersion, str]) -> Path:
    """:param output_dir: output folder. :param planner_name: planner. :param version: PDMScore version.
    :return: the score table's path."""
    return Path(output_dir) / f"pdm_score_{planner_name}_{PDMScoreVersion.parse(version).value}.csv"


def score_scenarios(
    scenarios: Sequence[AbstractScenario],
    planner_name: str,
    planner_params: Optional[Mapping[str, Any]] = None,
    version: Union[PDMScoreVersion, str] = PDMScoreVersion.V1_0,
    out_csv: Optional[Union[str, Path]] = None,
    workers: int = 1,
    map_radius: float = DEFAULT_RADIUS,
    resume: bool = True,
) -> List[Dict[str, object]]:
    """PDMScore of a core planner over nuPlan scenarios, one row per token (scenario order).

    :param scenarios: nuPlan scenarios (unique tokens).
    :param planner_name: core registry name.
    :param planner_params: its config fields.
    :param version: PDMScore version.
    :param out_csv: score table, rewritten atomically after every scenario (None: not written).
    :param workers: processes (1: this process).
    :param map_radius: [m] map region radius.
    :param resume: keep error-free rows of ``out_csv`` (same planner and version) instead of scoring again.
    :return: the rows.
    """
    version = PDMScoreVersion.parse(version)
    if int(workers) != workers or workers < 1:
        raise NuPlanScoringError(f"workers must be a positive integer, got {workers!r}")
    tokens = [s.token for s in scenarios]
    duplicated = sorted({t for t in tokens if tokens.count(t) > 1})
    if duplicated:
        raise NuPlanScoringError(f"scenario tokens appear more than once: {duplicated[:5]}")
    setup = _ScorerSetup(planner_name, dict(planner_params or {}), version, float(map_radius))
    planner = build_planner(planner_name, **setup.planner_params)  # bad options fail here, not inside a worker
    done: Dict[str, Dict[str, object]] = {}
    if out_csv is not None and resume:
        for row in read_rows(out_csv):
            if row["version"] == version.value and not row["error"] and row["token"] in tokens:
                done[str(row["token"])] = row
    todo = [s for s in scenarios if s.token not in done]

    def keep(result: JobResult[Dict[str, object]]) -> None:
        scenario = todo[result.index]
        if result.value is not None:
            row = result.value
        else:  # a worker that died or could not build its planner: this scenario's error, scored again on resume
            row = _fail(_row_of(scenario, planner.name(), version), result.exception or RuntimeError(result.error))
        done[str(row["token"])] = row
        if out_csv is not None:
            write_rows([done[t] for t in tokens if t in done], out_csv)

    # threads_per_worker=None: each worker keeps torch's own thread count, as this adapter always has
    options = JobOptions(workers=int(workers), threads_per_worker=None)
    run_jobs(functools.partial(_Scorer, setup, planner if workers == 1 else None), todo, options, on_result=keep)
    rows = [done[t] for t in tokens]
    if out_csv is not None:
        write_rows(rows, out_csv)
    return rows


# ----------------------------------------------------------------------------------------- mining
def mined_filter_yaml(tokens: Sequence[str], version: Union[PDMScoreVersion, str], gamma: float, num_candidates: int) -> str:
    """:param tokens: mined tokens. :param version: PDMScore version used. :param gamma: threshold.
    :param num_candidates: scenarios judged. :return: a nuPlan ScenarioFilter config selecting exactly ``tokens``."""
    import yaml  # PyYAML ships with hydra-core

    body = {
        "_target_": "nuplan.planning.scenario_builder.scenario_filter.ScenarioFilter",
        "_convert_": "all",
        "scenario_types": None,
        "scenario_tokens": list(tokens),
        "log_names": None,
        "map_names": None,
        "num_scenarios_per_type": None,
        "limit_total_scenarios": None,
        "timestamp_threshold_s": None,
        "ego_displacement_minimum_m": None,
        "ego_start_speed_threshold": None,
        "ego_stop_speed_threshold": None,
        "speed_noise_tolerance": None,
        "expand_scenarios": False,
        "remove_invalid_goals": False,
        "shuffle": False,
    }
    header = (
        f"# Mined by betop_planner.nuplan.plugin.pdm_score (mode=mine): PDMScore {PDMScoreVersion.parse(version).value} at iteration 0,\n"
        f"# PDMScore({CAV_PLANNER}) < {gamma} and PDMScore({EXPERT_PLANNER}) >= {1.0 - gamma};\n"
        f"# {len(tokens)} of {num_candidates} candidate scenarios.\n"
    )
    return header + yaml.safe_dump(body, sort_keys=False)


def mine_scenarios(
    scenarios: Sequence[AbstractScenario],
    output_dir: Union[str, Path],
    version: Union[PDMScoreVersion, str] = PDMScoreVersion.V1_0,
    gamma: float = GAMMA,
    filter_name: str = DEFAULT_FILTER_NAME,
    workers: int = 1,
    map_radius: float = DEFAULT_RADIUS,
    resume: bool = True,
) -> Tuple[List[str], Path]:
    """Score CAV and the expert on every scenario and write the mined tokens as a nuPlan scenario filter.

    :param scenarios: candidate nuPlan scenarios.
    :param output_dir: folder of the score tables and of ``scenario_filter/<filter_name>.yaml``.
    :param version: PDMScore version.
    :param gamma: the criterion's threshold (in (0, 0.5)).
    :param filter_name: name of the written scenario filter.
    :param workers: processes.
    :param map_radius: [m] map region radius.
    :param resume: reuse the error-free rows of earlier runs.
    :return: (mined tokens in scenario order, path of the filter YAML).
    """
    is_inter(0.0, 1.0, gamma)  # a bad threshold fails before any scoring
    if not filter_name or "/" in filter_name or filter_name.endswith(".yaml"):
        raise NuPlanScoringError(f"filter_name must be a bare config name, got {filter_name!r}")
    out = Path(output_dir)
    tables = {}
    for name in (CAV_PLANNER, EXPERT_PLANNER):
        tables[name] = score_scenarios(scenarios, name, {}, version, csv_path(out, name, version), workers, map_radius, resume)
    ok = [i for i, (c, e) in enumerate(zip(tables[CAV_PLANNER], tables[EXPERT_PLANNER])) if not c["error"] and not e["error"]]
    cav = {str(tables[CAV_PLANNER][i]["token"]): float(tables[CAV_PLANNER][i]["score"]) for i in ok}  # type: ignore[arg-type]
    expert = {str(tables[EXPERT_PLANNER][i]["token"]): float(tables[EXPERT_PLANNER][i]["score"]) for i in ok}  # type: ignore[arg-type]
    mined = [str(t) for t in select_inter(cav, expert, gamma)]  # type: ignore[arg-type]  # keyed by token here, not (type, seed)
    path = atomic_write_text(out / "scenario_filter" / f"{filter_name}.yaml", mined_filter_yaml(mined, version, gamma, len(scenarios)))
    return mined, path


# ------------------------------------------------------------------------------- nuPlan scenarios
def _requested_tokens(scenario_filter: ScenarioFilter) -> List[str]:
    return [t if isinstance(t, str) else str(list(t)[-1]) for t in (scenario_filter.scenario_tokens or [])]


def check_tokens_found(scenario_filter: ScenarioFilter, scenarios: Sequence[AbstractScenario]) -> None:
    """:param scenario_filter: the filter used. :param scenarios: what the builder returned.
    Raises :class:`NuPlanScoringError` naming requested tokens that are not among the scenarios."""
    found = {s.token for s in scenarios}
    missing = [t for t in _requested_tokens(scenario_filter) if t not in found]
    if missing:
        raise NuPlanScoringError(f"{len(missing)} scenario token(s) of the filter were not found by the scenario builder: {missing[:10]}")


def with_betop_search_path(overrides: Sequence[str]) -> List[str]:
    """Make sure betop's nuPlan configs are on the search path even where Hydra does not find the
    search-path plugin (the package imported from a source tree that is not on ``sys.path``).

    :param overrides: Hydra overrides; a ``hydra.searchpath=[...]`` among them gets betop's path appended.
    :return: the overrides, with a search path that holds nuPlan's and betop's configs.
    """
    from betop_planner.nuplan.plugin.hydra_plugin import BETOP_NUPLAN_CONFIG_PATH

    out = list(overrides)
    for i, item in enumerate(out):
        key, _, value = item.partition("=")
        if key.lstrip("+") == "hydra.searchpath":
            value = value.strip()
            if BETOP_NUPLAN_CONFIG_PATH not in value and value.endswith("]"):
                inner = value[1:-1].strip()
                out[i] = f"{key}=[{inner + ',' if inner else ''}{BETOP_NUPLAN_CONFIG_PATH}]"
            return out
    return out + [f"hydra.searchpath=[{','.join(NUPLAN_SEARCH_PATH + (BETOP_NUPLAN_CONFIG_PATH,))}]"]


def build_nuplan_scenarios(overrides: Sequence[str]) -> List[AbstractScenario]:
    """Compose nuPlan's simulation config with Hydra overrides and return the filtered scenarios.

    :param overrides: e.g. ``["scenario_builder=betop_synthetic", "scenario_filter=test14_inter"]``.
    :return: the builder's scenarios for the filter (every requested token present).
    """
    from hydra import compose, initialize_config_module
    from hydra.core.global_hydra import GlobalHydra
    from hydra.utils import instantiate
    from nuplan.planning.script.builders.scenario_filter_builder import build_scenario_filter, is_valid_token
    from nuplan.planning.utils.multithreading.worker_sequential import Sequential

    from betop_planner.nuplan.world.scenario_builder import SyntheticScenarioBuilder

    GlobalHydra.instance().clear()
    initialize_config_module(NUPLAN_CONFIG_MODULE, version_base=None)
    try:
        cfg = compose(NUPLAN_CONFIG_NAME, overrides=with_betop_search_path(overrides))
    finally:
        GlobalHydra.instance().clear()
    builder = instantiate(cfg.scenario_builder)
    tokens = cfg.scenario_filter.get("scenario_tokens") or []
    if isinstance(builder, SyntheticScenarioBuilder) and not all(map(is_valid_token, tokens)):
        # synthetic tokens ("cut_in-10000") are not nuPlan's 16-hex tokens that the devkit's builder checks for
        scenario_filter = instantiate(cfg.scenario_filter)
    else:
        scenario_filter = build_scenario_filter(cfg.scenario_filter)
    scenarios = builder.get_scenarios(scenario_filter, Sequential())
    check_tokens_found(scenario_filter, scenarios)
    return scenarios


# ------------------------------------------------------------------------------------ entry point
def _parse_value(text: str) -> Any:
    import yaml

    return yaml.safe_load(text) if text != "" else ""


def parse_arguments(argv: Sequence[str]) -> Tuple[Dict[str, Any], Dict[str, Any], List[str]]:
    """Split ``key=value`` arguments into this tool's options, the planner's fields and nuPlan overrides.

    :param argv: command-line arguments.
    :return: (options with defaults filled in, planner fields, Hydra overrides).
    """
    options: Dict[str, Any] = {
        "mode": "score",
        "planner": "pdm_closed",
        "version": "v1.0",
        "output_dir": None,
        "workers": 1,
        "gamma": GAMMA,
        "filter_name": DEFAULT_FILTER_NAME,
        "resume": True,
        "map_radius": DEFAULT_RADIUS,
    }
    planner_fields: Dict[str, Any] = {}
    overrides: List[str] = []
    for arg in argv:
        key, sep, value = arg.partition("=")
        if not sep:
            raise NuPlanScoringError(f"arguments are key=value overrides, got {arg!r}")
        if key in OWN_KEYS:
            options[key] = value if key in ("planner", "version", "output_dir", "filter_name", "mode") else _parse_value(value)
        elif key.startswith("planner."):
            # a nested field (planner.cost.lambda_m=0.3) becomes a mapping, as the planner configs take it
            *path, leaf = key[len("planner.") :].split(".")
            node = planner_fields
            for part in path:
                node = node.setdefault(part, {})
            node[leaf] = _parse_value(value)
        else:
            overrides.append(arg)
    if options["mode"] not in MODES:
        raise NuPlanScoringError(f"mode must be one of {MODES}, got {options['mode']!r}")
    if not options["output_dir"]:
        raise NuPlanScoringError("output_dir=DIR is required")
    PDMScoreVersion.parse(options["version"])
    if not any(o.split("=", 1)[0].lstrip("+") == "scenario_builder" for o in overrides):
        raise NuPlanScoringError("scenario_builder=... is required (e.g. scenario_builder=nuplan_challenge or betop_synthetic)")
    return options, planner_fields, overrides


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Run the entry point (see the module docstring).

    :param argv: arguments (default ``sys.argv[1:]``).
    :return: exit status.
    """
    options, planner_fields, overrides = parse_arguments(list(sys.argv[1:] if argv is None else argv))
    scenarios = build_nuplan_scenarios(overrides)
    out = Path(options["output_dir"])
    if options["mode"] == "score":
        rows = score_scenarios(
            scenarios,
            options["planner"],
            planner_fields,
            options["version"],
            csv_path(out, options["planner"], options["version"]),
            int(options["workers"]),
            float(options["map_radius"]),
            bool(options["resume"]),
        )
        scores = np.array([float(r["score"]) for r in rows])  # type: ignore[arg-type]
        errors = sum(1 for r in rows if r["error"])
        print(
            f"PDMScore {options['version']} of {options['planner']} over {len(rows)} scenarios: "
            f"{scores.mean() if len(scores) else float('nan'):.4f} ({errors} errors) -> {csv_path(out, options['planner'], options['version'])}"
        )
    else:
        mined, path = mine_scenarios(
            scenarios,
            out,
            options["version"],
            float(options["gamma"]),
            options["filter_name"],
            int(options["workers"]),
            float(options["map_radius"]),
            bool(options["resume"]),
        )
        print(
            f"mined {len(mined)} of {len(scenarios)} scenarios -> {path}\n"
            f"use: hydra.searchpath=[{','.join(NUPLAN_SEARCH_PATH)},file://{path.parent.parent.resolve()}] "
            f"scenario_filter={options['filter_name']}"
        )
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())


__all__ = [
    "CSV_COLUMNS",
    "NuPlanScoringError",
    "build_nuplan_scenarios",
    "check_tokens_found",
    "csv_path",
    "main",
    "mine_scenarios",
    "mined_filter_yaml",
    "parse_arguments",
    "read_rows",
    "score_scenario",
    "score_scenarios",
    "PDM_LOG_CONFIG",
    "write_rows",
]
