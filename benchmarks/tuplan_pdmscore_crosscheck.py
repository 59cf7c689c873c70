"""Our PDMScore against tuplan_garage's ``PDMScorer``: the same simulated ego states, the same observation.

Per synthetic scenario (our core generator, served to the devkit by
:class:`~betop_planner.nuplan.world.scenario.SyntheticScenario`), our PDMScore
(:func:`betop_planner.evaluation.pdm_score.pdm_score_log`) plans once at iteration 0, tracks the
4 s trajectory of PDM-Closed (the progress reference, row 0) and of the scored planner (row 1)
with the LQR + kinematic bicycle, and scores both with our PDM scorer against the logged
(non-reactive) agents. The script records exactly what our scorer was given - the simulated
states, the observation (the logged agents' future boxes, 4 s + the 0.9 s TTC look-ahead), the
route centreline - and hands the same arrays to tuplan_garage's ``PDMScorer.score_proposals``:

- states: our rear-axle states in tuplan's ``StateIndex`` layout (its angular velocity and
  acceleration, which its scorer does not read, are 0);
- observation: a tuplan ``PDMObservation`` at observation resolution 1 whose occupancy map at
  step t holds the box of every object active at t in ours (ids, sizes and poses copied), and whose
  ``unique_objects`` are the objects at the present (their type, heading and velocity: what
  tuplan's collision classifier reads); objects ours ignores (touching ego at the present) are left
  out; no red-light polygons (our scorer has none);
- centreline: a ``PDMPath`` through our centreline's points; the drivable-area map, on-route lanes
  and intersection layer are tuplan's own, from the devkit map of the scenario; the drivable-area
  map reaches as far as the lanes our scorer tests (the farthest footprint corner + 1 m), since
  tuplan's PDM-Closed's fixed 50 m (``--map-radius 50``) ends short of a 4 s path at 13 m/s and
  sets DAC to 0 there.

It prints, per scenario and version, every sub-score of the scored planner (NC no at-fault
collision, DAC drivable area, DDC driving direction, MP making progress, TTC, C comfort, EP ego
progress, the score) from both and the largest absolute difference over both rows.

Versions (``betop_planner/evaluation/pdm_score.py``):

- **v1.0**: score = NC x DAC x DDC x (5 EP + 5 TTC + 2 C) / 12, EP normalised when the best
  progress exceeds 0.1 m. This is tuplan_garage's own aggregation, so tuplan's score is its
  ``score_proposals`` output. Our v1.0 sums oncoming progress over a sliding 1 s window (navsim's
  ``driving_direction_horizon``); tuplan sums it over each contiguous stretch in oncoming lanes.
- **v1.1**: DDC leaves the multipliers (a weighted metric of weight 0) and the progress threshold is
  5 m. tuplan_garage has no v1.1: its column re-aggregates tuplan's sub-scores (NC, DAC, TTC, C and
  raw progress) by the v1.1 rule in this script.

Neither tuplan_garage's scorer nor ours has a "making progress" multiplier (nuPlan's
``ego_is_making_progress``); its row is printed as absent on both sides.

Needs the devkit and tuplan_garage installed (docs/nuplan.md, docs/crosscheck.md); for example

    python benchmarks/tuplan_pdmscore_crosscheck.py --seed 45000 --planner pdm_closed --json pdmscore_xcheck.json

Exit status 0 when every sub-score agrees within ``--tol``, 1 otherwise.
"""

from __future__ import annotations

import argparse
import json
import sys
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Dict, Iterator, List, Optional

import numpy as np

import betop_planner.evaluation.pdm_score as core_pdm_score
from betop_planner.common.geometry import box_corners
from betop_planner.common.state import EgoIndex
from betop_planner.evaluation.pdm_score import PDMScoreVersion, pdm_score_log, scorer_config
from betop_planner.nuplan.conversions import CORE_TO_NUPLAN_TYPE
from betop_planner.nuplan.world.scenario import SyntheticScenario
from betop_planner.planners.registry import build_planner
from betop_planner.scenarios import SCENARIO_TYPES

sys.path.insert(0, str(Path(__file__).resolve().parent))  # the PDM-Closed cross-check beside this script
from tuplan_pdm_crosscheck import TUPLAN_MULTI, TUPLAN_WEIGHTED, tuplan_commit  # noqa: E402

#: sub-scores in print order: (label, our PDMScores field, tuplan's metric name or None where absent)
ROWS = (
    ("NC  no at-fault collision", "no_collision"),
    ("DAC drivable area", "drivable_area"),
    ("DDC driving direction", "driving_direction"),
    ("MP  making progress", None),
    ("TTC time to collision", "ttc"),
    ("C   comfort", "comfort"),
    ("EP  ego progress", "progress"),
    ("    score", "score"),
    ("    raw progress [m]", "progress_raw"),
)
MAP_RADIUS = 50.0  # [m] tuplan's PDM-Closed map_radius (its drivable-area map's reach)
SCORED = 1  # row of the scored planner (row 0: the PDM-Closed reference)


@contextmanager
def tapped_core_scorer() -> Iterator[List[Dict[str, Any]]]:
    """Record what our PDMScore hands its scorer and what it returns (wraps ``PDMScorer.score``).

    :return: (context) a list that receives one dict per ``score`` call: states, observation, centreline, dt, scores.
    """
    calls: List[Dict[str, Any]] = []
    base = core_pdm_score.PDMScorer

    class Tap(base):  # type: ignore[misc, valid-type]
        def score(self, states, observation, centerline, dt):  # type: ignore[no-untyped-def]
            scores = super().score(states, observation, centerline, dt)
            calls.append({"states": np.asarray(states), "observation": observation, "centerline": np.asarray(centerline), "dt": dt, "scores": scores})
            return scores

    core_pdm_score.PDMScorer = Tap
    try:
        yield calls
    finally:
        core_pdm_score.PDMScorer = base


def tuplan_states(states: np.ndarray) -> np.ndarray:
    """:param states: [B, T+1, EgoIndex.SIZE] our rear-axle states. :return: [B, T+1, 11] in tuplan's StateIndex layout."""
    from tuplan_garage.planning.simulation.planner.pdm_planner.utils.pdm_enums import StateIndex

    out = np.zeros(states.shape[:2] + (StateIndex.size(),), dtype=np.float64)
    pairs = (
        (StateIndex.X, EgoIndex.X),
        (StateIndex.Y, EgoIndex.Y),
        (StateIndex.HEADING, EgoIndex.HEADING),
        (StateIndex.VELOCITY_X, EgoIndex.VX),
        (StateIndex.VELOCITY_Y, EgoIndex.VY),
        (StateIndex.ACCELERATION_X, EgoIndex.AX),
        (StateIndex.ACCELERATION_Y, EgoIndex.AY),
        (StateIndex.STEERING_ANGLE, EgoIndex.STEERING),
        (StateIndex.STEERING_RATE, EgoIndex.STEERING_RATE),
    )
    for theirs, ours in pairs:
        out[..., theirs] = states[..., ours]
    return out


def tuplan_observation(obs: Any, steps: int) -> Any:
    """tuplan's ``PDMObservation`` holding our observation's boxes, one occupancy map per 0.1 s step.

    :param obs: our :class:`~betop_planner.planners.pdm.observation.PDMObservation`.
    :param steps: occupancy maps to build (steps past our observation's end hold its last step, as ours does).
    :return: the tuplan observation, ready for ``score_proposals``.
    """
    import shapely
    from nuplan.common.actor_state.agent import Agent
    from nuplan.common.actor_state.oriented_box import OrientedBox
    from nuplan.common.actor_state.scene_object import SceneObjectMetadata
    from nuplan.common.actor_state.state_representation import StateSE2, StateVector2D
    from nuplan.common.actor_state.static_object import StaticObject
    from nuplan.common.actor_state.tracked_objects_types import TrackedObjectType
    from nuplan.planning.simulation.trajectory.trajectory_sampling import TrajectorySampling
    from tuplan_garage.planning.simulation.planner.pdm_planner.observation.pdm_object_manager import PDMObjectManager
    from tuplan_garage.planning.simulation.planner.pdm_planner.observation.pdm_observation import PDMObservation
    from tuplan_garage.planning.simulation.planner.pdm_planner.observation.pdm_occupancy_map import PDMOccupancyMap

    sampling = TrajectorySampling(num_poses=steps, interval_length=obs.dt)
    out = PDMObservation(sampling, sampling, MAP_RADIUS, observation_sample_res=1)
    manager = PDMObjectManager()
    active = obs.active
    ids = [str(i) for i in obs.ids]
    for m, token in enumerate(ids):
        if not active[m].any():
            continue
        k = int(np.argmax(active[m]))  # the present, or the first step the object exists
        x, y, h = obs.poses[m, k]
        box = OrientedBox(StateSE2(float(x), float(y), float(h)), float(obs.sizes[m, 0]), float(obs.sizes[m, 1]), 1.5)
        meta = SceneObjectMetadata(timestamp_us=0, token=token, track_id=m, track_token=token)
        kind = CORE_TO_NUPLAN_TYPE[int(obs.types[m])]
        if kind == TrackedObjectType.GENERIC_OBJECT:
            obj = StaticObject(kind, box, meta)
        else:
            obj = Agent(kind, box, StateVector2D(*map(float, obs.velocities[m, k])), meta)
        manager.add_object(obj)
    maps = []
    for t in range(steps + 1):
        s = min(t, obs.num_steps)
        here = np.nonzero(active[:, s])[0]
        corners = box_corners(obs.poses[here, s], obs.sizes[here, 0], obs.sizes[here, 1]) if len(here) else np.zeros((0, 4, 2))
        maps.append(PDMOccupancyMap([ids[m] for m in here], shapely.polygons(corners)))
    out._occupancy_maps = maps
    out._object_manager = manager
    out._global_to_local_idcs = list(range(steps + 1))
    out._collided_track_ids = []
    out._initialized = True
    return out


def our_lane_reach(states: np.ndarray) -> float:
    """:param states: [B, T+1, EgoIndex.SIZE] scored states. :return: [m] the radius of the lanes our scorer tests
    (the farthest footprint corner from the present centre + 1 m, at most its ``lane_search_radius``)."""
    from betop_planner.metrics.pdm_scorer import PDMScorerConfig, ego_footprints

    center, corners = ego_footprints(states)
    return min(float(np.linalg.norm(corners - center[0, 0, :2], axis=-1).max()) + 1.0, PDMScorerConfig().lane_search_radius)


def tuplan_map_inputs(scenario: SyntheticScenario, map_radius: float) -> Dict[str, Any]:
    """:param scenario: the devkit scenario. :param map_radius: [m] reach of the drivable-area map.
    :return: tuplan's route-lane dict, drivable-area map and map API for it."""
    from nuplan.common.maps.maps_datatypes import SemanticMapLayer
    from tuplan_garage.planning.simulation.planner.pdm_planner.observation.pdm_observation_utils import get_drivable_area_map

    map_api = scenario.map_api
    lanes: Dict[str, Any] = {}
    for rb_id in scenario.get_route_roadblock_ids():
        block = map_api.get_map_object(rb_id, SemanticMapLayer.ROADBLOCK) or map_api.get_map_object(rb_id, SemanticMapLayer.ROADBLOCK_CONNECTOR)
        for lane in block.interior_edges:
            lanes[lane.id] = lane
    ego = scenario.initial_ego_state
    return {"route_lane_dict": lanes, "drivable_area_map": get_drivable_area_map(map_api, ego, map_radius), "map_api": map_api, "ego": ego}


def tuplan_scores(call: Dict[str, Any], scenario: SyntheticScenario, map_radius: Optional[float] = None) -> Dict[str, np.ndarray]:
    """Score the recorded proposals with tuplan_garage's ``PDMScorer``.

    :param call: one record of :func:`tapped_core_scorer`.
    :param scenario: the devkit scenario (map, route, initial ego state).
    :param map_radius: [m] reach of tuplan's drivable-area map; None: our scorer's lane reach.
    :return: tuplan's [B] sub-scores by our field names, plus its raw progress and its score.
    """
    from nuplan.common.actor_state.state_representation import StateSE2
    from nuplan.planning.simulation.trajectory.trajectory_sampling import TrajectorySampling
    from tuplan_garage.planning.simulation.planner.pdm_planner.scoring.pdm_scorer import PDMScorer
    from tuplan_garage.planning.simulation.planner.pdm_planner.utils.pdm_path import PDMPath

    states = call["states"]
    horizon = states.shape[1] - 1
    line = call["centerline"]
    heading = np.arctan2(np.diff(line[:, 1]), np.diff(line[:, 0]))
    path = PDMPath([StateSE2(float(x), float(y), float(h)) for (x, y), h in zip(line, np.append(heading, heading[-1]))])
    inputs = tuplan_map_inputs(scenario, our_lane_reach(states) if map_radius is None else map_radius)
    scorer = PDMScorer(TrajectorySampling(num_poses=horizon, interval_length=call["dt"]))
    observation = tuplan_observation(call["observation"], horizon + 9)  # tuplan's TTC looks 0.9 s ahead
    score = scorer.score_proposals(
        tuplan_states(states),
        inputs["ego"],
        observation,
        path,
        inputs["route_lane_dict"],
        inputs["drivable_area_map"],
        inputs["map_api"],
    )
    out = {name: np.asarray(scorer._multi_metrics[i], dtype=np.float64) for i, name in enumerate(TUPLAN_MULTI)}
    out.update({name: np.asarray(scorer._weighted_metrics[i], dtype=np.float64) for i, name in enumerate(TUPLAN_WEIGHTED)})
    out["progress_raw"] = np.asarray(scorer._progress_raw, dtype=np.float64)
    out["score"] = np.asarray(score, dtype=np.float64)
    return out


def reaggregate_v1_1(sub: Dict[str, np.ndarray], threshold: float) -> Dict[str, np.ndarray]:
    """PDMScore v1.1 from tuplan's sub-scores: NC x DAC x (5 EP + 5 TTC + 2 C) / 12, EP normalised above ``threshold``.

    :param sub: :func:`tuplan_scores` output. :param threshold: [m] v1.1's progress threshold.
    :return: the same sub-scores with v1.1's EP and score.
    """
    mult = sub["no_collision"] * sub["drivable_area"]
    raw = sub["progress_raw"] * mult
    ep = raw / raw.max() if raw.max() > threshold else np.where(mult == 0.0, 0.0, 1.0)
    return dict(sub, progress=ep, score=mult * (5.0 * ep + 5.0 * sub["ttc"] + 2.0 * sub["comfort"]) / 12.0)


def compare(scenario_type: str, seed: int, planner_name: str, version: PDMScoreVersion, map_radius: Optional[float] = None) -> Dict[str, Any]:
    """:return: one scenario's record: both sides' sub-scores (scored row) and the max abs difference over both rows."""
    scenario = SyntheticScenario.from_reference(scenario_type, seed)
    with tapped_core_scorer() as calls:
        ours_row = pdm_score_log(scenario.log, build_planner(planner_name), version)
    call = calls[-1]
    theirs = tuplan_scores(call, scenario, map_radius)
    if version == PDMScoreVersion.V1_1:
        theirs = reaggregate_v1_1(theirs, scorer_config(version).progress_distance_threshold)
    ours = call["scores"]
    record: Dict[str, Any] = {"scenario": f"{scenario_type}:{seed}", "version": version.value, "ours": {}, "tuplan": {}, "max_abs_diff": {}}
    record.update({"reference_ours": {}, "reference_tuplan": {}, "rows_differing": {}})
    for _, field in ROWS:
        if field is None:
            continue
        a, b = np.asarray(getattr(ours, field), dtype=np.float64), theirs[field]
        record["ours"][field], record["tuplan"][field] = float(a[SCORED]), float(b[SCORED])
        record["reference_ours"][field], record["reference_tuplan"][field] = float(a[0]), float(b[0])
        record["max_abs_diff"][field] = float(np.max(np.abs(a - b)))
        record["rows_differing"][field] = [int(i) for i in np.nonzero(np.abs(a - b) > 0)[0]]
    record["check"] = abs(record["ours"]["score"] - float(ours_row["score"]))  # the tap saw the scored call
    return record


def print_record(rec: Dict[str, Any], tol: float) -> None:
    """Print one record's sub-scores of the scored planner side by side (ours, tuplan's); the difference is over both rows."""
    print(f"{rec['scenario']} PDMScore {rec['version']}  (ours, tuplan_garage)")
    for label, field in ROWS:
        if field is None:
            print(f"  {label:28s} {'absent':>10s} {'absent':>10s}")
            continue
        d = rec["max_abs_diff"][field]
        where = "" if d <= tol else "  DIFFERS in " + " and ".join(("the reference", "the scored planner")[i] for i in rec["rows_differing"][field])
        print(f"  {label:28s} {rec['ours'][field]:10.6f} {rec['tuplan'][field]:10.6f}  max |diff| {d:.3g}{where}")


def main(argv: Optional[List[str]] = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seed", type=int, default=45000)
    parser.add_argument("--types", default=",".join(SCENARIO_TYPES), help="comma-separated scenario types")
    parser.add_argument("--planner", default="pdm_closed", help="core registry name of the scored planner")
    parser.add_argument("--versions", default=",".join(v.value for v in PDMScoreVersion))
    parser.add_argument("--tol", type=float, default=1e-6)
    parser.add_argument(
        "--map-radius",
        type=float,
        default=None,
        help=f"[m] reach of tuplan's drivable-area map (tuplan's PDM-Closed: {MAP_RADIUS:g}); default: the lanes our scorer tests",
    )
    parser.add_argument("--tuplan-commit", default=None, help="tuplan_garage's commit when its checkout is not a git clone")
    parser.add_argument("--json", default=None, help="write the records here")
    args = parser.parse_args(argv)
    versions = [PDMScoreVersion.parse(v) for v in args.versions.split(",") if v]
    types = [t for t in args.types.split(",") if t]
    unknown = [t for t in types if t not in SCENARIO_TYPES]
    if unknown:
        parser.error(f"unknown scenario types {unknown}; known: {list(SCENARIO_TYPES)}")
    commit = tuplan_commit(args.tuplan_commit)
    print(f"tuplan_garage {commit}; planner {args.planner}; seed {args.seed}; tol {args.tol}")
    records = []
    for version in versions:
        for scenario_type in types:
            rec = compare(scenario_type, args.seed, args.planner, version, args.map_radius)
            records.append(rec)
            print_record(rec, args.tol)
    worst: Dict[str, Dict[str, float]] = {}
    for rec in records:
        per = worst.setdefault(rec["version"], {})
        for field, d in rec["max_abs_diff"].items():
            per[field] = max(per.get(field, 0.0), d)
    agree = all(d <= args.tol for per in worst.values() for d in per.values())
    for version, per in worst.items():
        print(f"max |diff| {version}: " + ", ".join(f"{k} {v:.3g}" for k, v in per.items()))
    print(f"{'every sub-score agrees within' if agree else 'sub-scores differ beyond'} {args.tol} over {len(records)} scenario-versions")
    if args.json:
        summary = {"tuplan_garage": commit, "planner": args.planner, "seed": args.seed, "tol": args.tol, "records": records}
        Path(args.json).write_text(json.dumps(summary, indent=1))
    return 0 if agree else 1


if __name__ == "__main__":
    sys.exit(main())
