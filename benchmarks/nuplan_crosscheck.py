"""Our closed-loop metrics vs nuPlan's metric engine on the same synthetic scenarios.

Each (planner, challenge, scenario) runs twice: the planner behind nuPlan's API in the devkit's own
``Simulation``, scored by nuPlan's metric engine, and the core planner in our simulator, scored by
``betop_planner.metrics``. Prints, per planner and challenge, how many sub-metric values agree
within the tolerance, then every value that differs (with the largest ego-position gap between the
two runs, which tells a metric difference from a behaviour difference).

Needs the nuPlan devkit and this package installed (see docs/nuplan.md); for example

    python benchmarks/nuplan_crosscheck.py --planners idm,pdm_closed,betop \\
        --challenges closed_loop_nonreactive_agents,closed_loop_reactive_agents --seeds 31000-31002

``--scenarios 'cut_in:31000-31002,zipper_merge:31005'`` picks scenarios instead of all types x seeds.
``--idm open_loop_types=nuplan`` runs our reactive agents with nuPlan's open-loop list (bicycles
vanish, as in nuPlan's CLS-R); any ``key=value`` of ``IDMAgentsConfig`` goes.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path
from typing import Dict, List, Tuple

import numpy as np

from betop_planner.app.cli import NETWORK_SHARE, TABLE_COLUMNS
from betop_planner.metrics.closed_loop import closed_loop_metrics
from betop_planner.nuplan.plugin.simulation_setup import run_in_nuplan
from betop_planner.nuplan.world.scenario import SyntheticScenario
from betop_planner.planners.registry import build_planner
from betop_planner.scenarios import SCENARIO_TYPES, generate
from betop_planner.sim.engine import Simulator, SimulatorConfig
from betop_planner.sim.idm_agents import IDMAgentsConfig

#: the closed-loop sub-metrics, by nuPlan's metric names, with the short names `betop simulate` prints
METRICS = {k: v for k, v in TABLE_COLUMNS["closed_loop"].items() if k not in ("score", "latency_p50_ms", NETWORK_SHARE)}
#: core planner name -> the nuPlan planner config that wraps it
NUPLAN_PLANNER = {
    "idm": "betop_core_idm",
    "constant_velocity": "betop_core_constant_velocity",
    "pdm_closed": "pdm_closed",
    "betop": "betop",
    "betop_network": "betop_network",
    "betop_pdm": "betop_pdm",
}
CHALLENGES = {"closed_loop_nonreactive_agents": "cls_nr", "closed_loop_reactive_agents": "cls_r", "closed_loop_interactive_agents": "cls_i"}
#: challenge -> the nuPlan experiment that runs it and its overrides (the interactive closed loop
#: is CLS-R's experiment with our observation in place of the IDM agents)
NUPLAN_EXPERIMENT = {"closed_loop_interactive_agents": ("closed_loop_reactive_agents", ("observation=betop_interactive_agents",))}


def parse_seeds(text: str) -> List[int]:
    """:param text: ``a-b`` or ``a,b,c`` or a mix. :return: the seeds."""
    out: List[int] = []
    for part in text.split(","):
        lo, _, hi = part.strip().partition("-")
        out.extend(range(int(lo), int(hi or lo) + 1))
    return out


def parse_scenarios(text: str) -> List[Tuple[str, int]]:
    """:param text: ``type:seeds,type:seeds`` (seeds as in :func:`parse_seeds`, ``-`` ranges only).
    :return: (type, seed) pairs."""
    out: List[Tuple[str, int]] = []
    for part in text.split(","):
        scenario_type, _, seeds = part.strip().partition(":")
        if scenario_type not in SCENARIO_TYPES:
            raise SystemExit(f"unknown scenario type '{scenario_type}'; types: {', '.join(SCENARIO_TYPES)}")
        out.extend((scenario_type, s) for s in parse_seeds(seeds))
    return out


def compare_one(
    planner: str, challenge: str, scenario_type: str, seed: int, out: Path, idm: IDMAgentsConfig = IDMAgentsConfig()
) -> Dict[str, object]:
    """Run one scenario in both simulators.

    :param planner: core planner name (a key of :data:`NUPLAN_PLANNER`).
    :param challenge: nuPlan experiment name (a key of :data:`CHALLENGES`).
    :param scenario_type: synthetic scenario type.
    :param seed: its seed.
    :param out: scratch output folder.
    :param idm: our reactive agents' config (CLS-R).
    :return: a row: both metric dicts, the largest ego deviation [m] and mean step times [ms].
    """
    log = generate(scenario_type, seed)
    experiment, overrides = NUPLAN_EXPERIMENT.get(challenge, (challenge, ()))
    run = run_in_nuplan(SyntheticScenario(log), experiment, NUPLAN_PLANNER[planner], out, overrides)
    theirs = run.scores()
    history = Simulator(SimulatorConfig(challenge=CHALLENGES[challenge], idm=idm)).run(log, build_planner(planner))
    ours = closed_loop_metrics(history)
    xy = np.array([[s.ego_state.rear_axle.x, s.ego_state.rear_axle.y] for s in run.history.data])
    dev = float(np.linalg.norm(xy - history.ego[: len(xy), :2], axis=1).max())
    return {
        "planner": planner,
        "challenge": challenge,
        "scenario": f"{scenario_type}:{seed}",
        "nuplan": {k: theirs.get(k, float("nan")) for k in METRICS},
        "ours": {k: float(ours[k]) for k in METRICS},
        "max_ego_dev_m": dev,
        "step_ms_nuplan": float(np.mean(run.report.planner_report.compute_trajectory_runtimes) * 1e3),
        "step_ms_ours": float(np.nanmean(history.step_times_s) * 1e3),
    }


def main() -> None:
    """Parse the arguments, run every comparison and print the agreement table."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--planners", default="idm", help=f"comma-separated, of {sorted(NUPLAN_PLANNER)}")
    parser.add_argument("--challenges", default=",".join(CHALLENGES), help="comma-separated nuPlan experiments")
    parser.add_argument("--seeds", default="10000", help="seeds for every scenario type: 'a-b' or 'a,b'")
    parser.add_argument("--scenarios", default=None, help="'type:seeds,...' instead of all types x --seeds")
    parser.add_argument("--tol", type=float, default=1e-6, help="largest |nuPlan - ours| that counts as agreement")
    parser.add_argument("--idm", default=None, help="our reactive agents' IDMAgentsConfig, 'key=value,...' (open_loop_types=nuplan)")
    parser.add_argument("--json", type=Path, default=None, help="also write every row to this JSON file")
    args = parser.parse_args()
    planners = [p.strip() for p in args.planners.split(",")]
    challenges = [c.strip() for c in args.challenges.split(",")]
    for p in planners:
        if p not in NUPLAN_PLANNER:
            raise SystemExit(f"unknown planner '{p}'; planners: {', '.join(sorted(NUPLAN_PLANNER))}")
    for c in challenges:
        if c not in CHALLENGES:
            raise SystemExit(f"unknown challenge '{c}'; challenges: {', '.join(CHALLENGES)}")
    idm = IDMAgentsConfig.from_text(args.idm)
    cases = parse_scenarios(args.scenarios) if args.scenarios else [(t, s) for s in parse_seeds(args.seeds) for t in SCENARIO_TYPES]

    rows: List[Dict[str, object]] = []
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as out:
        for planner in planners:
            for challenge in challenges:
                for scenario_type, seed in cases:
                    row = compare_one(planner, challenge, scenario_type, seed, Path(out), idm)
                    rows.append(row)
                    bad = [k for k in METRICS if not abs(row["nuplan"][k] - row["ours"][k]) <= args.tol]
                    print(
                        f"  {planner} {CHALLENGES[challenge]} {row['scenario']}: dev {row['max_ego_dev_m']:.1e} m, "
                        f"{'agree' if not bad else 'differ: ' + ' '.join(METRICS[k] for k in bad)}",
                        flush=True,
                    )
                    if args.json is not None:  # after every row, so a run cut short keeps what it measured
                        args.json.write_text(json.dumps(rows, indent=1))

    scenarios = args.scenarios or f"all {len(SCENARIO_TYPES)} types x seeds {args.seeds}"
    print(f"\n{len(cases)} scenarios ({scenarios}), tolerance {args.tol:g}, {time.perf_counter() - start:.0f} s\n")
    print("| planner | challenge | agree | of | scenarios with a difference | step ms nuPlan / ours |")
    print("|---|---|---|---|---|---|")
    for planner in planners:
        for challenge in challenges:
            sel = [r for r in rows if r["planner"] == planner and r["challenge"] == challenge]
            agree = sum(abs(r["nuplan"][k] - r["ours"][k]) <= args.tol for r in sel for k in METRICS)
            differ = sum(any(not abs(r["nuplan"][k] - r["ours"][k]) <= args.tol for k in METRICS) for r in sel)
            step_nu = np.mean([r["step_ms_nuplan"] for r in sel])
            step_ours = np.mean([r["step_ms_ours"] for r in sel])
            print(f"| {planner} | {CHALLENGES[challenge]} | {agree} | {len(sel) * len(METRICS)} | {differ} | {step_nu:.1f} / {step_ours:.1f} |")
    diffs = [(r, k) for r in rows for k in METRICS if not abs(r["nuplan"][k] - r["ours"][k]) <= args.tol]
    if diffs:
        print("\n| planner | challenge | scenario | metric | nuPlan | ours | max ego dev [m] |")
        print("|---|---|---|---|---|---|---|")
        for r, k in diffs:
            print(
                f"| {r['planner']} | {CHALLENGES[r['challenge']]} | {r['scenario']} | {METRICS[k]} | "
                f"{r['nuplan'][k]:.6g} | {r['ours'][k]:.6g} | {r['max_ego_dev_m']:.2g} |"
            )
    else:
        print("\nevery sub-metric value agrees")


if __name__ == "__main__":
    main()
