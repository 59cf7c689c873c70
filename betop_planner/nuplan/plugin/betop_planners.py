"""BeTop, BeTop-PDM and PDM-Closed behind nuPlan's planner API (``planner=betop|betop_pdm|pdm_closed``).

Thin subclasses of :class:`~betop_planner.nuplan.plugin.planners.CorePlannerAdapter`: each builds the core
registry planner of the same name from its constructor arguments (the fields of the core config
dataclass), and its report adds the core planner's per-stage times (BeTop: features / inference /
scoring; PDM-Closed: forecast / proposals / simulation / scoring; BeTop-PDM: both sets).

Checkpoints: ``checkpoint=None`` means the core config's default (``BeTopPlannerConfig().checkpoint``
or ``BeTopMotionModelConfig().checkpoint``, ``"shipped"``: the model in ``betop_planner/checkpoints/``).
A relative path is looked up in the working directory,
in Hydra's original working directory (nuPlan's scripts change into the output folder) and beside
the package; a checkpoint that is not given, or not found, fails at construction naming the path.

Models: BeTop and BeTop-PDM build their core planner when nuPlan initialises them, in the process
that runs the scenario (nuPlan builds all planners in its main process and pickles them to its
workers), and take BeTopNet from a per-process cache keyed by the checkpoint file's SHA-256 and the
device: a worker process loads each checkpoint once, however many scenarios it runs.

Stage times: the core planner keeps cumulative stage statistics from its last ``initialize``, and
the adapter re-initialises it whenever the converted map region changes. The adapter therefore
snapshots the core's report around each step and keeps one snapshot per core "segment"; the
summary merges the segments (step-weighted means; p95 as the largest segment p95, an upper bound
once the core was re-initialised).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence, Type

from nuplan.planning.simulation.planner.abstract_planner import PlannerInitialization, PlannerInput
from nuplan.planning.simulation.planner.planner_report import PlannerReport
from nuplan.planning.simulation.trajectory.abstract_trajectory import AbstractTrajectory

from betop_planner.common.io import sha256_file
from betop_planner.common.overrides import WiringError, coerce_fields
from betop_planner.nuplan.plugin.map_api import DEFAULT_RADIUS
from betop_planner.nuplan.plugin.planners import CorePlannerAdapter, CorePlannerReport
from betop_planner.planners.baselines import PlannerConfigError
from betop_planner.planners.betop.shipped import SHIPPED, SHIPPED_CHECKPOINT, CheckpointNotFoundError
from betop_planner.planners.plan_sources import PLAN_SOURCES, step_count_key

logger = logging.getLogger(__name__)

PACKAGE_ROOT = Path(__file__).resolve().parents[1]  # .../betop_planner
NUM_STEPS_KEY = "num_steps"
#: core report counters summed over segments (every other numeric key ending in "_ms" is a timing)
COUNT_KEYS = (
    "num_steps",
    "num_fallbacks",
    "num_emergency_brakes",
    "num_path_builds",
    "num_non_finite_output_fallbacks",
    "num_imminent_collision_fallbacks",
    "num_exception_fallbacks",
    *(step_count_key(source) for source in PLAN_SOURCES),  # where the executed steps' plans came from
)
SUMMARY_PREFIX = "core_"


class CheckpointPathError(CheckpointNotFoundError):
    """A learned planner's checkpoint is not given or does not exist (the message names the path)."""


# ------------------------------------------------------------------------------------ model cache
#: (checkpoint SHA-256, device) -> the loaded BeTopNet, for this process
_MODELS: Dict[tuple, Any] = {}
#: checkpoint loads this process has done (the cache's misses)
MODEL_LOADS: List[str] = []


def checkpoint_digest(path: Path) -> str:
    """:param path: a checkpoint file. :return: its SHA-256 (hex): the cache key, so an edited file is reloaded."""
    return sha256_file(path)


def cached_model(path: Path, device: str, num_threads: Optional[int]) -> Any:
    """BeTopNet from a checkpoint, loaded (strictly checked) once per process and device.

    :param path: checkpoint file.
    :param device: torch device.
    :param num_threads: torch CPU threads of the first load.
    :return: the model (shared: inference only, it holds no per-scenario state).
    """
    from betop_planner.planners.betop.inference import BeTopInference

    key = (checkpoint_digest(path), str(device))
    if key not in _MODELS:
        _MODELS[key] = BeTopInference.from_checkpoint(str(path), device=device, num_threads=num_threads).model
        MODEL_LOADS.append(key[0])
        logger.info("betop_planner: loaded BeTopNet %s (sha256 %s) in process %d", path, key[0][:12], os.getpid())
    return _MODELS[key]


# ------------------------------------------------------------------------------------ checkpoints
def _original_cwd() -> Optional[Path]:
    """:return: Hydra's original working directory when a Hydra app is running, else None."""
    try:
        from hydra.core.hydra_config import HydraConfig
        from hydra.utils import get_original_cwd

        return Path(get_original_cwd()) if HydraConfig.initialized() else None
    except (ImportError, ValueError):
        return None


def resolve_nuplan_checkpoint(checkpoint: Optional[str], default: Optional[str], planner: str) -> Path:
    """The checkpoint file a learned planner loads.

    :param checkpoint: path given to the nuPlan planner, or ``"shipped"`` (None: use ``default``).
    :param default: the core planner config's default checkpoint (``"shipped"``: the package's model).
    :param planner: planner name, for the message.
    :return: an existing file (absolute).
    """
    chosen = checkpoint if checkpoint is not None else default
    if chosen is None or str(chosen).strip() == "":
        raise CheckpointPathError(
            f"nuPlan planner '{planner}' needs a BeTopNet checkpoint: none was given "
            f"(planner.{planner}.checkpoint=/path/to/model.pt or '{SHIPPED}') and the core config has no default"
        )
    if str(chosen) == SHIPPED:
        candidates = [SHIPPED_CHECKPOINT]
    else:
        path = Path(os.path.expanduser(str(chosen)))
        roots = [] if path.is_absolute() else [Path.cwd(), _original_cwd(), PACKAGE_ROOT.parent, PACKAGE_ROOT]
        candidates = [path] if path.is_absolute() else [root / path for root in roots if root is not None]
    for candidate in candidates:
        if candidate.is_file():
            return candidate.resolve()
    looked = ", ".join(str(c) for c in dict.fromkeys(candidates))
    raise CheckpointPathError(f"nuPlan planner '{planner}': checkpoint '{chosen}' does not exist (looked at {looked})")


# ------------------------------------------------------------------------------- nested configs
def coerce_nested_configs(config_cls: type, options: Mapping[str, Any]) -> Dict[str, Any]:
    """Turn mappings given for dataclass-valued fields (e.g. PDM-Closed's ``proposal`` / ``scorer``) into
    those dataclasses, as Hydra hands nested YAML over as dicts.

    :param config_cls: a config dataclass whose nested fields have a ``default_factory``.
    :param options: keyword options (other keys pass through unchanged).
    :return: the options with nested mappings replaced by dataclass instances.
    """
    out = dict(options)
    for f in dataclasses.fields(config_cls):
        value = out.get(f.name)
        if isinstance(value, list) and isinstance(f.default, tuple):
            out[f.name] = tuple(value)  # YAML sequences arrive as lists; the configs hold tuples
            continue
        if not isinstance(value, Mapping) or f.default_factory is dataclasses.MISSING:  # type: ignore[misc]
            continue
        nested_cls = type(f.default_factory())  # type: ignore[misc]
        if not dataclasses.is_dataclass(nested_cls):
            continue
        known = {g.name for g in dataclasses.fields(nested_cls)}
        unknown = sorted(set(value) - known)
        if unknown:
            raise PlannerConfigError(f"{config_cls.__name__}.{f.name} has no option(s) {unknown}; known: {sorted(known)}")
        out[f.name] = nested_cls(**coerce_nested_configs(nested_cls, value))
    return out


def _check_fields(planner: str, options: Mapping[str, Any], config_classes: Sequence[type]) -> Dict[str, Any]:
    """Name unknown options, and options of the wrong type (``planner.<planner>.<field>: expected
    ...``), before the core builds (and loads) anything.

    :return: the options, coerced by their fields' declared types.
    """
    known = set()
    for cls in config_classes:
        known |= {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(options) - known)
    if unknown:
        raise PlannerConfigError(f"nuPlan planner '{planner}' has no option(s) {unknown}; known: {sorted(known)}")
    try:
        return coerce_fields(config_classes, options, f"planner.{planner}")
    except WiringError as error:  # a nested field's name or any value's type
        raise PlannerConfigError(str(error)) from None


# ------------------------------------------------------------------------------------- reports
def _numeric_report(report: Mapping[str, object]) -> Dict[str, float]:
    """The counters and ``*_ms`` timings of a core planner report (text, lists and dicts dropped)."""
    out: Dict[str, float] = {}
    for key, value in report.items():
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            continue
        if key in COUNT_KEYS or key.endswith("_ms"):
            out[key] = float(value)
    return out


def summarize_stage_segments(segments: Sequence[Mapping[str, float]]) -> Dict[str, float]:
    """Merge per-segment core reports into one summary (keys prefixed ``core_``).

    Counters are summed; ``*_mean_ms`` are averaged weighted by each segment's ``num_steps``
    (NaN segments skipped); ``*_p95_ms`` and ``*_max_ms`` / ``max_*_ms`` take the largest value.

    :param segments: numeric core reports, one per core initialisation.
    :return: summary statistics (NaN where no segment has a value).
    """
    keys: List[str] = []
    for seg in segments:
        keys.extend(k for k in seg if k not in keys)
    summary: Dict[str, float] = {}
    for key in keys:
        values = [(float(seg[key]), float(seg.get(NUM_STEPS_KEY, 1.0))) for seg in segments if key in seg]
        finite = [(v, w) for v, w in values if math.isfinite(v)]
        if key in COUNT_KEYS:
            result = float(sum(v for v, _ in finite))
        elif not finite:
            result = float("nan")
        elif "mean" in key:
            weight = sum(w for _, w in finite)
            result = sum(v * w for v, w in finite) / weight if weight > 0 else float("nan")
        else:  # p95 / max: a bound over segments
            result = max(v for v, _ in finite)
        summary[SUMMARY_PREFIX + key] = result
    return summary


@dataclass(frozen=True)
class CoreStageReport(CorePlannerReport):
    """:class:`CorePlannerReport` plus the wrapped core planner's stage times.

    :param core_stage_segments: numeric core reports (``num_steps``, ``features_mean_ms``,
        ``inference_p95_ms``, ``scoring_mean_ms``, ...), one per core initialisation.
    """

    core_stage_segments: List[Dict[str, float]] = field(default_factory=list, compare=False)
    process_id: float = field(default_factory=lambda: float(os.getpid()), compare=False)
    process_model_loads: float = field(default_factory=lambda: float(len(MODEL_LOADS)), compare=False)

    def compute_summary_statistics(self) -> Dict[str, float]:
        """:return: the adapter's runtime statistics plus :func:`summarize_stage_segments` of the core's,
        and the process that ran the scenario with the checkpoint loads it had done by then (nuPlan
        writes these into ``runner_report.parquet``: a worker's loads stay at 1 per checkpoint)."""
        summary = super().compute_summary_statistics()
        summary.update(summarize_stage_segments(self.core_stage_segments))
        summary["process_id"] = self.process_id
        summary["process_model_loads"] = self.process_model_loads
        return summary


# ------------------------------------------------------------------------------------- planners
class _StageReportingAdapter(CorePlannerAdapter):
    """A :class:`CorePlannerAdapter` whose report carries the core planner's stage times.

    :param planner_name: core registry name.
    :param planner_params: its options.
    :param map_radius: [m] map region radius.
    :param display_name: what :meth:`name` returns.
    """

    def __init__(self, planner_name: str, planner_params: Mapping[str, Any], map_radius: float, display_name: str) -> None:
        self._display_name = display_name
        super().__init__(planner_name, planner_params, map_radius)
        self._segments: List[Dict[str, float]] = []
        self._open_segment: Optional[Dict[str, float]] = None

    def name(self) -> str:
        """Inherited, see superclass."""
        return self._display_name

    @property
    def core_planner(self):  # type: ignore[no-untyped-def]
        """:return: the wrapped core planner."""
        return self._core

    def initialize(self, initialization: PlannerInitialization) -> None:
        """Inherited, see superclass; also forgets the stage times of a previous scenario."""
        super().initialize(initialization)
        self._segments, self._open_segment = [], None

    def compute_planner_trajectory(self, current_input: PlannerInput) -> AbstractTrajectory:
        """Inherited, see superclass; snapshots the core report around the step (see the module docstring)."""
        # before this scenario's first step the core still holds the previous scenario's statistics
        before = self._open_segment
        try:
            return super().compute_planner_trajectory(current_input)
        finally:
            after = _numeric_report(self._core.generate_planner_report())
            if before is not None and after != before:
                n_before, n_after = before.get(NUM_STEPS_KEY, 0.0), after.get(NUM_STEPS_KEY, 0.0)
                if n_before > 0 and (n_after < n_before or n_after == 1.0):
                    self._segments.append(before)  # the core was re-initialised in this step
            self._open_segment = after

    def stage_segments(self) -> List[Dict[str, float]]:
        """:return: the core's numeric reports so far, one per core initialisation (the open one last)."""
        segments = list(self._segments)
        if self._open_segment is not None and self._open_segment.get(NUM_STEPS_KEY, 0.0) > 0:
            segments.append(dict(self._open_segment))
        return segments

    def generate_planner_report(self, clear_stats: bool = True) -> PlannerReport:
        """Inherited, see superclass: a :class:`CoreStageReport`."""
        base = super().generate_planner_report(clear_stats)
        assert isinstance(base, CorePlannerReport)
        report = CoreStageReport(
            compute_trajectory_runtimes=base.compute_trajectory_runtimes,
            conversion_runtimes=base.conversion_runtimes,
            core_planner_runtimes=base.core_planner_runtimes,
            fallback_reasons=base.fallback_reasons,
            core_stage_segments=self.stage_segments(),
        )
        if clear_stats:
            self._segments, self._open_segment = [], None
        return report


class NuPlanBeTopPlanner(_StageReportingAdapter):
    """The core BeTop planner (BeTopNet + contingency-branch scorer) inside nuPlan (``planner=betop``).

    :param checkpoint: BeTopNet checkpoint (None: ``BeTopPlannerConfig().checkpoint``).
    :param map_radius: [m] map region converted for the core planner.
    :param config_fields: any other field of :class:`~betop_planner.planners.betop.config.BeTopPlannerConfig`
        (device, num_threads, strict, and the nested ``forecast``, ``candidates``, ``cost``, ``selection``,
        ``safety`` as mappings).
    """

    lazy_core = True
    #: the core preset (``betop_planner.planners.betop.PRESETS``) and the name in nuPlan's results
    preset = "betop"

    def __init__(self, checkpoint: Optional[str] = None, map_radius: float = DEFAULT_RADIUS, **config_fields: Any) -> None:
        from betop_planner.planners.betop.config import PRESETS, RENAMED, BeTopPlannerConfig, merge_options, refuse_renamed

        refuse_renamed(config_fields, RENAMED, f"planner.{self.preset}")
        # the preset's nested fields first: a nested mapping coerced alone would fill them with the defaults
        config_fields = _check_fields(self.preset, merge_options(PRESETS[self.preset], config_fields), [BeTopPlannerConfig])
        path = resolve_nuplan_checkpoint(checkpoint, BeTopPlannerConfig().checkpoint, self.preset)
        super().__init__(self.preset, {**config_fields, "checkpoint": str(path)}, map_radius, self.preset)
        self.checkpoint = path

    def _build_core(self):  # type: ignore[no-untyped-def]
        """:return: the core BeTop planner around this process's cached model."""
        from betop_planner.planners.betop.config import preset_config
        from betop_planner.planners.betop.inference import BeTopInference
        from betop_planner.planners.betop.planner import BeTopPlanner

        cfg = preset_config(self.preset, **self._params)
        model = cached_model(self.checkpoint, cfg.device, cfg.num_threads)
        inference = BeTopInference(model, device=cfg.device, num_threads=cfg.num_threads, num_decoded_agents=cfg.num_decoded_agents)
        return BeTopPlanner(cfg, inference=inference, name=self.preset)


class NuPlanBeTopNetworkPlanner(NuPlanBeTopPlanner):
    """BeTop over the network's own plans only inside nuPlan (``planner=betop_network``): the
    core ``betop_network`` preset (no braked paths, no centreline candidates, no separate
    drivable-area term), any other BeTop field as for ``planner=betop``."""

    preset = "betop_network"


class NuPlanBeTopPDMPlanner(_StageReportingAdapter):
    """PDM-Closed with BeTopNet as motion model inside nuPlan (``planner=betop_pdm``).

    :param checkpoint: BeTopNet checkpoint (None: ``BeTopMotionModelConfig().checkpoint``).
    :param map_radius: [m] map region converted for the core planner.
    :param config_fields: fields of :class:`~betop_planner.planners.betop.config.BeTopMotionModelConfig`
        (device, num_threads, ``forecast`` as a mapping) and of
        :class:`~betop_planner.planners.pdm.pdm_closed.PDMClosedConfig` (``proposal`` / ``scorer`` as mappings).
    """

    lazy_core = True

    def __init__(self, checkpoint: Optional[str] = None, map_radius: float = DEFAULT_RADIUS, **config_fields: Any) -> None:
        from betop_planner.planners.betop.config import RENAMED_MOTION_MODEL, BeTopMotionModelConfig, refuse_renamed
        from betop_planner.planners.pdm.pdm_closed import PDMClosedConfig

        refuse_renamed(config_fields, RENAMED_MOTION_MODEL, "planner.betop_pdm")
        config_fields = _check_fields("betop_pdm", config_fields, [BeTopMotionModelConfig, PDMClosedConfig])
        path = resolve_nuplan_checkpoint(checkpoint, BeTopMotionModelConfig().checkpoint, "betop_pdm")
        options = coerce_nested_configs(PDMClosedConfig, config_fields)
        super().__init__("betop_pdm", {**options, "checkpoint": str(path)}, map_radius, "betop_pdm")
        self.checkpoint = path

    def _build_core(self):  # type: ignore[no-untyped-def]
        """:return: the core BeTop-PDM planner around this process's cached model."""
        from betop_planner.planners.betop.config import BeTopMotionModelConfig
        from betop_planner.planners.betop.inference import BeTopInference
        from betop_planner.planners.betop.motion_model import BeTopMotionModel
        from betop_planner.planners.betop_pdm import BeTopPDMPlanner
        from betop_planner.planners.pdm.pdm_closed import PDMClosedConfig

        mm_names = {f.name for f in dataclasses.fields(BeTopMotionModelConfig)}
        mm_cfg = BeTopMotionModelConfig(**{k: v for k, v in self._params.items() if k in mm_names})
        pdm_cfg = PDMClosedConfig(**{k: v for k, v in self._params.items() if k not in mm_names})
        model = cached_model(self.checkpoint, mm_cfg.device, mm_cfg.num_threads)
        inference = BeTopInference(model, device=mm_cfg.device, num_threads=mm_cfg.num_threads, num_decoded_agents=mm_cfg.num_decoded_agents)
        return BeTopPDMPlanner(pdm_cfg, BeTopMotionModel(inference, mm_cfg))


class NuPlanPDMClosedPlanner(_StageReportingAdapter):
    """The core PDM-Closed (constant-velocity forecasts) inside nuPlan (``planner=pdm_closed``).

    :param map_radius: [m] map region converted for the core planner.
    :param config_fields: fields of :class:`~betop_planner.planners.pdm.pdm_closed.PDMClosedConfig`
        (``proposal`` / ``scorer`` as mappings of ProposalConfig / PDMScorerConfig fields).
    """

    def __init__(self, map_radius: float = DEFAULT_RADIUS, **config_fields: Any) -> None:
        from betop_planner.planners.pdm.pdm_closed import PDMClosedConfig

        config_fields = _check_fields("pdm_closed", config_fields, [PDMClosedConfig])
        super().__init__("pdm_closed", coerce_nested_configs(PDMClosedConfig, config_fields), map_radius, "pdm_closed")


NUPLAN_PLANNERS: Dict[str, Type[_StageReportingAdapter]] = {
    "betop": NuPlanBeTopPlanner,
    "betop_network": NuPlanBeTopNetworkPlanner,
    "betop_pdm": NuPlanBeTopPDMPlanner,
    "pdm_closed": NuPlanPDMClosedPlanner,
}

__all__ = [
    "CheckpointPathError",
    "CoreStageReport",
    "MODEL_LOADS",
    "NUPLAN_PLANNERS",
    "NuPlanBeTopNetworkPlanner",
    "NuPlanBeTopPDMPlanner",
    "NuPlanBeTopPlanner",
    "NuPlanPDMClosedPlanner",
    "cached_model",
    "checkpoint_digest",
    "coerce_nested_configs",
    "resolve_nuplan_checkpoint",
    "summarize_stage_segments",
]
