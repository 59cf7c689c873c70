"""Our PDM-Closed against tuplan_garage's, step by step, inside nuPlan's simulator.

One devkit ``Simulation`` per synthetic scenario (our scenario builder, CLS-NR) is driven by
tuplan_garage's ``PDMClosedPlanner``. At every step both planners plan from the very same
``PlannerInput``; the script compares, step by step,

- the proposals' simulated states (when both sets have the same count), their scores and the
  sub-scores (NC, DAC, DDC, EP, TTC, C), and the chosen proposal, at the first step whose
  trajectories differ (each of tuplan's proposals paired with our nearest);
- the output trajectory (rear-axle x, y, heading at every 0.1 s both cover).

It prints, per scenario, the steps where the chosen trajectories agree within ``--tol`` metres, and
the first step where they do not, with what differed there. Our planner runs with its nuPlan
defaults (``config/nuplan/planner/pdm_closed.yaml``) unless ``--ours`` gives overrides, e.g.
``--ours map_radius=50``.

Needs the devkit and tuplan_garage installed (docs/nuplan.md, docs/crosscheck.md); for example

    python benchmarks/tuplan_pdm_crosscheck.py --seeds 45000 --json crosscheck_tuplan.json

The commit of tuplan_garage it ran against is read from its installed checkout when it is a git
clone, else from ``--tuplan-commit`` (requirements/nuplan.txt names the tested one).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import tempfile
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

import numpy as np
from hydra.utils import instantiate

from betop_planner.nuplan.plugin.simulation_setup import compose_simulation_config, simulation_from_config
from betop_planner.nuplan.world.scenario import SyntheticScenario
from betop_planner.scenarios import SCENARIO_TYPES

#: tuplan_garage's pdm_closed_planner.yaml, as its file gives it
TUPLAN_PDM_CLOSED = {
    "trajectory_poses": 80,
    "proposal_poses": 40,
    "interval_s": 0.1,
    "speed_limit_fraction": [0.2, 0.4, 0.6, 0.8, 1.0],
    "fallback_target_velocity": 15.0,
    "min_gap_to_lead_agent": 1.0,
    "headway_time": 1.5,
    "accel_max": 1.5,
    "decel_max": 3.0,
    "lateral_offsets": [-1.0, 1.0],
    "map_radius": 50.0,
}
#: tuplan's MultiMetricIndex / WeightedMetricIndex rows, by our PDMScores field names
TUPLAN_MULTI = ("no_collision", "drivable_area", "driving_direction")
TUPLAN_WEIGHTED = ("progress", "ttc", "comfort")


def tuplan_planner() -> Any:
    """:return: tuplan_garage's PDM-Closed with its own configuration's values."""
    from nuplan.planning.simulation.trajectory.trajectory_sampling import TrajectorySampling
    from tuplan_garage.planning.simulation.planner.pdm_planner.pdm_closed_planner import PDMClosedPlanner
    from tuplan_garage.planning.simulation.planner.pdm_planner.proposal.batch_idm_policy import BatchIDMPolicy

    c = TUPLAN_PDM_CLOSED
    return PDMClosedPlanner(
        trajectory_sampling=TrajectorySampling(num_poses=c["trajectory_poses"], interval_length=c["interval_s"]),
        proposal_sampling=TrajectorySampling(num_poses=c["proposal_poses"], interval_length=c["interval_s"]),
        idm_policies=BatchIDMPolicy(
            speed_limit_fraction=list(c["speed_limit_fraction"]),
            fallback_target_velocity=c["fallback_target_velocity"],
            min_gap_to_lead_agent=c["min_gap_to_lead_agent"],
            headway_time=c["headway_time"],
            accel_max=c["accel_max"],
            decel_max=c["decel_max"],
        ),
        lateral_offsets=list(c["lateral_offsets"]),
        map_radius=c["map_radius"],
    )


class ScoreTap:
    """Keeps what tuplan's scorer saw and returned at the last step (wraps ``score_proposals``)."""

    def __init__(self, planner: Any) -> None:
        self.states: Optional[np.ndarray] = None
        self.scores: Optional[np.ndarray] = None
        self.scorer = planner._scorer
        inner = self.scorer.score_proposals

        def tapped(states: np.ndarray, *args: Any, **kwargs: Any) -> np.ndarray:
            self.scores = np.asarray(inner(states, *args, **kwargs), dtype=np.float64)
            self.states = np.asarray(states, dtype=np.float64)
            return self.scores

        self.scorer.score_proposals = tapped

    def sub_scores(self) -> Dict[str, np.ndarray]:
        """:return: our sub-score names -> tuplan's [P] values at the last step."""
        out = {name: np.asarray(self.scorer._multi_metrics[i], dtype=np.float64) for i, name in enumerate(TUPLAN_MULTI)}
        out.update({name: np.asarray(self.scorer._weighted_metrics[i], dtype=np.float64) for i, name in enumerate(TUPLAN_WEIGHTED)})
        return out


def trajectory_poses(trajectory: Any, start_us: int, steps: int, interval_s: float) -> np.ndarray:
    """:return: [N, 3] rear-axle x, y, heading at start + k x interval (k = 1..), as far as the trajectory reaches."""
    end_us = trajectory.end_time.time_us
    out = []
    for k in range(1, steps + 1):
        t = start_us + int(round(k * interval_s * 1e6))
        if t > end_us:
            break
        state = trajectory.get_state_at_time(type(trajectory.start_time)(t))
        out.append([state.rear_axle.x, state.rear_axle.y, state.rear_axle.heading])
    return np.asarray(out, dtype=np.float64).reshape(-1, 3)


def compare_scenario(scenario_type: str, seed: int, out_dir: Path, ours_overrides: List[str], tol: float) -> Dict[str, Any]:
    """Drive one scenario with tuplan's planner; plan with both at every step; compare.

    :return: the scenario's record (steps, agreeing steps, the first differing step's facts).
    """
    scenario = SyntheticScenario.from_reference(scenario_type, seed)
    cfg = compose_simulation_config(
        ["+simulation=closed_loop_nonreactive_agents", "planner=pdm_closed", "worker=sequential", f"output_dir={out_dir}"]
        + [f"planner.pdm_closed.{o}" for o in ours_overrides]
    )
    ours = instantiate(cfg.planner["pdm_closed"])
    theirs = tuplan_planner()
    tap = ScoreTap(theirs)
    simulation = simulation_from_config(cfg, scenario)
    init = simulation.initialize()
    ours.initialize(init)
    theirs.initialize(init)
    record: Dict[str, Any] = {"scenario": f"{scenario_type}:{seed}", "steps": 0, "same_trajectory": 0, "first_difference": None}
    gaps: List[float] = []
    while simulation.is_simulation_running():
        planner_input = simulation.get_planner_input()
        start_us = planner_input.history.current_state[0].time_point.time_us
        t_traj = theirs.compute_trajectory(planner_input)
        o_traj = ours.compute_trajectory(planner_input)
        a = trajectory_poses(t_traj, start_us, TUPLAN_PDM_CLOSED["trajectory_poses"], TUPLAN_PDM_CLOSED["interval_s"])
        b = trajectory_poses(o_traj, start_us, TUPLAN_PDM_CLOSED["trajectory_poses"], TUPLAN_PDM_CLOSED["interval_s"])
        n = min(len(a), len(b))
        gap = float(np.max(np.linalg.norm(a[:n, :2] - b[:n, :2], axis=1))) if n else float("inf")
        gaps.append(gap)
        step = ours._core.last_step  # the core PDM-Closed's record of this step
        t_choice = int(np.argmax(tap.scores)) if tap.scores is not None else -1
        o_choice = int(step.chosen) if step is not None else -1
        record["steps"] += 1
        record["same_trajectory"] += int(gap <= tol)
        if record["first_difference"] is None and gap > tol:
            record["first_difference"] = step_facts(record["steps"] - 1, gap, tap, step, t_choice, o_choice, len(a), len(b))
        simulation.propagate(t_traj)
    record["max_gap_m"] = float(max(gaps)) if gaps else 0.0
    return record


def step_facts(iteration: int, gap: float, tap: ScoreTap, step: Any, t_choice: int, o_choice: int, t_len: int, o_len: int) -> Dict[str, Any]:
    """:return: what differed at the first step whose trajectories differ."""
    facts: Dict[str, Any] = {"iteration": iteration, "gap_m": gap, "tuplan_choice": t_choice, "our_choice": o_choice, "poses": [t_len, o_len]}
    if step is None or tap.scores is None:
        return facts
    facts["proposals"] = [int(len(tap.scores)), int(len(step.scores.score))]
    ours = np.asarray(step.simulated)  # [P, S + 1, ...]; x, y lead both state layouts
    if tap.states is None or tap.states.shape[:2] != ours.shape[:2]:
        return facts
    # Each of tuplan's proposals is paired with our proposal whose simulated path is nearest (the
    # same index where the proposal sets agree: both put the centreline first).
    dist = np.abs(tap.states[:, None, :, :2] - ours[None, :, :, :2]).max(axis=(2, 3))  # [P_t, P_o]
    pair = dist.argmin(axis=1)  # [P_t]
    facts["our_index_of_tuplan_choice"] = int(pair[t_choice])
    facts["max_state_xy_diff_m"] = float(dist[np.arange(len(pair)), pair].max())
    facts["max_score_diff"] = float(np.max(np.abs(tap.scores - np.asarray(step.scores.score)[pair])))
    facts["max_sub_score_diff"] = {k: float(np.max(np.abs(v - np.asarray(getattr(step.scores, k))[pair]))) for k, v in tap.sub_scores().items()}
    return facts


def tuplan_commit(given: Optional[str]) -> str:
    """:return: the tuplan_garage commit: its installed checkout's HEAD when a git clone, else ``given``."""
    import tuplan_garage

    root = Path(tuplan_garage.__file__).resolve().parents[1]
    try:
        return subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return given or "unknown (not a git checkout; pass --tuplan-commit)"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", default="45000", help="comma-separated seeds; every scenario type at each")
    parser.add_argument("--types", default=",".join(SCENARIO_TYPES))
    parser.add_argument("--ours", default="", help="comma-separated overrides of our pdm_closed, e.g. map_radius=50")
    parser.add_argument("--tol", type=float, default=1e-3, help="[m] largest position gap counted as the same trajectory")
    parser.add_argument("--tuplan-commit", default=None)
    parser.add_argument("--json", default=None, help="write the records here")
    args = parser.parse_args()
    seeds = [int(s) for s in args.seeds.split(",") if s]
    overrides = [o for o in args.ours.split(",") if o]
    records: List[Dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as tmp:
        for seed in seeds:
            for scenario_type in args.types.split(","):
                rec = compare_scenario(scenario_type, seed, Path(tmp), overrides, args.tol)
                records.append(rec)
                first = rec["first_difference"]
                print(
                    f"{rec['scenario']:34s} steps {rec['steps']:4d}  same trajectory {rec['same_trajectory']:4d}  "
                    f"max gap {rec['max_gap_m']:.3g} m" + (f"  first difference at {first['iteration']}: {json.dumps(first)}" if first else "")
                )
    total: Tuple[int, int] = (sum(r["steps"] for r in records), sum(r["same_trajectory"] for r in records))
    commit = tuplan_commit(args.tuplan_commit)
    print(f"tuplan_garage {commit}: {total[1]} of {total[0]} steps give the same trajectory (within {args.tol} m)")
    if args.json:
        Path(args.json).write_text(json.dumps({"tuplan_garage": commit, "ours": overrides, "tol_m": args.tol, "records": records}, indent=1))


if __name__ == "__main__":
    main()
