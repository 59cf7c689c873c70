"""PDMScore (navsim's non-reactive, 4 s proxy of nuPlan's closed-loop score), versioned.

The score of a planner on a scenario, as the BeTop paper computes it on Test14-Inter: at the
scenario's start (iteration 0) the planner plans once; its trajectory and PDM-Closed's
(the reference) are tracked for 4 s by the LQR + kinematic bicycle
(:func:`~betop_planner.control.controller.rollout_lqr_bicycle`) from the logged ego state, and both
are scored together by the PDM scorer against the logged (non-reactive) agents, so ego progress
is normalised by the better of the two. Sub-scores: NC (no at-fault collision), DAC (drivable
area), DDC (driving direction), TTC, C (comfort), EP (ego progress) and the score.

Versions (navsim ``navsim/planning/simulation/planner/pdm_planner/scoring/pdm_scorer.py``,
``PDMScorerConfig``, tags v1.0 and v1.1; aggregation in ``navsim/evaluate/pdm_score.py``):

- **v1.0**: score = NC x DAC x DDC x (5 EP + 5 TTC + 2 C) / 12; EP is normalised only when
  the best progress exceeds ``progress_distance_threshold = 0.1`` m (else EP = 1);
- **v1.1**: DDC moves from the multipliers (``MultiMetricIndex``) into the weighted metrics
  (``WeightedMetricIndex.DRIVING_DIRECTION``) with ``driving_direction_weight = 0.0``, so it is
  reported but does not change the score: score = NC x DAC x (5 EP + 5 TTC + 2 C) / 12; and
  ``progress_distance_threshold = 5.0`` m.

Both use navsim's ``driving_direction_horizon = 1.0`` s: oncoming progress is summed over a
sliding 1 s window (navsim's code indexes that window along the proposal axis - an apparent bug;
we sum along time as the parameter intends). As in navsim, velocities of the planned
trajectory are ignored: only its poses are tracked.
"""

from __future__ import annotations

import csv
import io
from enum import Enum
from pathlib import Path
from typing import Callable, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np

from betop_planner.common.io import atomic_write_text
from betop_planner.common.state import EgoIndex
from betop_planner.control.controller import rollout_lqr_bicycle
from betop_planner.metrics.pdm_scorer import PDMScorer, PDMScorerConfig
from betop_planner.planners.interface import AbstractPlanner, PlannerInitialization, PlannerInput
from betop_planner.planners.pdm.motion_models import LogReplayMotionModel
from betop_planner.planners.pdm.observation import PDMObservation
from betop_planner.planners.pdm.pdm_closed import PDMClosedPlanner
from betop_planner.planners.pdm.proposals import ProposalConfig, build_proposal_paths
from betop_planner.scene import ScenarioLog
from betop_planner.sim.runner import ScenarioSpec, default_log_factory
from betop_planner.trajectory import Trajectory

HORIZON_STEPS = 40  # 4 s at 0.1 s (navsim's proposal sampling)
DRIVING_DIRECTION_HORIZON_S = 1.0  # navsim's driving_direction_horizon
SUB_SCORES = ("nc", "dac", "ddc", "ttc", "c", "ep", "score")
CSV_COLUMNS = ("scenario_id", "scenario_type", "seed", "planner", "version") + SUB_SCORES + ("error",)


class PDMScoreVersion(str, Enum):
    """Which navsim definition a PDMScore number follows."""

    V1_0 = "v1.0"
    V1_1 = "v1.1"

    @staticmethod
    def parse(value: Union["PDMScoreVersion", str]) -> "PDMScoreVersion":
        """:param value: a version or its name ("v1.0", "v1.1"). :return: the version."""
        if isinstance(value, PDMScoreVersion):
            return value
        for v in PDMScoreVersion:
            if str(value).lower() in (v.value, v.name.lower()):
                return v
        raise ValueError(f"unknown PDMScore version {value!r}; valid: {[v.value for v in PDMScoreVersion]}")


def scorer_config(version: Union[PDMScoreVersion, str]) -> PDMScorerConfig:
    """:param version: PDMScore version. :return: the PDM scorer configuration that defines it."""
    version = PDMScoreVersion.parse(version)
    if version == PDMScoreVersion.V1_0:
        return PDMScorerConfig(
            driving_direction_multiplier=True,
            driving_direction_horizon_s=DRIVING_DIRECTION_HORIZON_S,
            progress_distance_threshold=0.1,
        )
    return PDMScorerConfig(
        driving_direction_multiplier=False,
        driving_direction_weight=0.0,
        driving_direction_horizon_s=DRIVING_DIRECTION_HORIZON_S,
        progress_distance_threshold=5.0,
    )


def _initialize(planner: AbstractPlanner, log: ScenarioLog) -> None:
    if getattr(planner, "requires_scenario", False):
        planner.initialize_with_log(log)  # type: ignore[attr-defined]
    planner.initialize(PlannerInitialization(log.map, log.route_roadblock_ids, log.mission_goal, log.scenario_id))


def _sample_poses(trajectory: Trajectory, start_time_s: float, num_steps: int, dt: float) -> np.ndarray:
    """[num_steps + 1, 3] poses at the scoring step; times past the trajectory's end hold its last pose."""
    trajectory.validate(min_horizon_s=0.0)
    times = start_time_s + dt * np.arange(num_steps + 1)
    return np.stack([trajectory.state_at(float(t))[: EgoIndex.HEADING + 1] for t in times])


def pdm_score_log(
    log: ScenarioLog,
    planner: AbstractPlanner,
    version: Union[PDMScoreVersion, str] = PDMScoreVersion.V1_0,
    reference: Optional[AbstractPlanner] = None,
    iteration: int = 0,
    horizon_steps: int = HORIZON_STEPS,
) -> Dict[str, float]:
    """PDMScore of one planner on one scenario.

    :param log: the scenario.
    :param planner: the planner to score (initialised here).
    :param version: PDMScore version.
    :param reference: the reference whose progress normalises EP (default PDM-Closed, constant velocity).
    :param iteration: iteration at which the planner plans (the paper: 0).
    :param horizon_steps: simulated steps (4 s).
    :return: sub-scores nc, dac, ddc, ttc, c, ep and score of ``planner``.
    """
    version = PDMScoreVersion.parse(version)
    dt = log.dt
    scene = log.scene_at(iteration)
    reference = reference if reference is not None else PDMClosedPlanner()
    poses = []
    for p in (reference, planner):
        _initialize(p, log)
        traj = p.compute_planner_trajectory(PlannerInput(iteration, scene))
        poses.append(_sample_poses(traj, scene.time_s, horizon_steps, dt))
    ego0 = log.ego[log.step_index(iteration)]
    simulated = rollout_lqr_bicycle(np.repeat(ego0[None], 2, axis=0), np.stack(poses), dt, horizon_steps, dt)
    scorer_cfg = scorer_config(version)
    # the observation must cover the TTC look-ahead past the horizon
    forecast = LogReplayMotionModel(log).predict(scene, horizon_steps + max(scorer_cfg.ttc_offsets_steps), dt)
    observation = PDMObservation.from_forecast(forecast, ego0)
    centreline = build_proposal_paths(log.map, log.route_roadblock_ids, ego0[:3], ProposalConfig()).route.polyline
    scores = PDMScorer(log.map, log.route_roadblock_ids, scorer_cfg).score(simulated, observation, centreline, dt)
    i = 1  # navsim's layout: reference first, the scored planner second
    return {
        "nc": float(scores.no_collision[i]),
        "dac": float(scores.drivable_area[i]),
        "ddc": float(scores.driving_direction[i]),
        "ttc": float(scores.ttc[i]),
        "c": float(scores.comfort[i]),
        "ep": float(scores.progress[i]),
        "score": float(scores.score[i]),
    }


def write_csv_atomic(rows: Sequence[Dict[str, object]], path: Union[str, Path], columns: Sequence[str] = CSV_COLUMNS) -> Path:
    """Write rows to CSV through a temporary file in the same folder, then rename (never a half file).

    :param rows: dicts with (at least) the columns.
    :param path: output file.
    :param columns: column order.
    :return: the path.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(columns), extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow(row)
    atomic_write_text(path, buf.getvalue())
    return path


def pdm_score_scenarios(
    specs: Sequence[Union[Tuple[str, int], ScenarioSpec]],
    planner_factory: Callable[[], AbstractPlanner],
    version: Union[PDMScoreVersion, str] = PDMScoreVersion.V1_0,
    out_csv: Optional[Union[str, Path]] = None,
    log_factory: Optional[Callable[[object], ScenarioLog]] = None,
    reference_factory: Optional[Callable[[], AbstractPlanner]] = None,
) -> List[Dict[str, object]]:
    """PDMScore of a planner over scenarios, one row per scenario (written to CSV if asked).

    A planner that raises scores 0 on every sub-score, with the error in the row.

    :param specs: (scenario_type, seed) pairs or :class:`~betop_planner.sim.runner.ScenarioSpec`.
    :param planner_factory: builds the planner (once per scenario).
    :param version: PDMScore version.
    :param out_csv: CSV path (written atomically), or None.
    :param log_factory: spec -> log; default the package's scenario generator.
    :param reference_factory: builds the reference planner; default PDM-Closed.
    :return: rows with scenario_id, scenario_type, seed, planner, version, nc, dac, ddc, ttc, c, ep, score, error.
    """

    version = PDMScoreVersion.parse(version)
    make_log = log_factory or default_log_factory
    rows: List[Dict[str, object]] = []
    for raw in specs:
        spec = ScenarioSpec.coerce(raw)
        log = make_log(spec)
        planner = planner_factory()
        row: Dict[str, object] = {
            "scenario_id": log.scenario_id,
            "scenario_type": spec.scenario_type,
            "seed": spec.seed,
            "planner": planner.name(),
            "version": version.value,
            "error": "",
        }
        try:
            row.update(pdm_score_log(log, planner, version, reference_factory() if reference_factory else None))
        except Exception as error:  # noqa: BLE001 - one bad scenario or planner must not stop the batch
            row.update({k: 0.0 for k in SUB_SCORES})
            row["error"] = f"{type(error).__name__}: {error}"
        rows.append(row)
    if out_csv is not None:
        write_csv_atomic(rows, out_csv)
    return rows
