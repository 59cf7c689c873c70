"""Our closed-loop metrics vs nuPlan's metric engine on the same synthetic scenarios.

Runs the wrapped IDM baseline in nuPlan's own ``Simulation`` (built as the adapter tests build it)
and the core IDM planner in our simulator, one scenario per type, then prints a markdown table:
per sub-metric the nuPlan value, bold ``nuPlan/ours`` where they differ by more than 1e-3, the
largest ego-position difference between the two runs and the mean planner step of each.

Needs the nuPlan devkit (see docs/nuplan.md); run from the repository root:

    python benchmarks/nuplan_crosscheck.py --challenge closed_loop_nonreactive_agents --seed 10000
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # the adapter tests build nuPlan's Simulation

import test_nuplan_adapter as adapter_tests  # noqa: E402

from betop_planner.cli import TABLE_COLUMNS  # noqa: E402
from betop_planner.metrics.closed_loop import closed_loop_metrics  # noqa: E402
from betop_planner.nuplan.scenario import SyntheticScenario  # noqa: E402
from betop_planner.planners.registry import build_planner  # noqa: E402
from betop_planner.scenarios import SCENARIO_TYPES, generate  # noqa: E402
from betop_planner.sim.engine import simulate  # noqa: E402

# the closed-loop sub-metrics with the short names `betop simulate` prints
METRICS = {k: v for k, v in TABLE_COLUMNS["closed_loop"].items() if k not in ("score", "latency_p50_ms")}


def main() -> None:
    """Run both simulators per scenario type and print the comparison table."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--challenge", default="closed_loop_nonreactive_agents")
    parser.add_argument("--seed", type=int, default=10000)
    args = parser.parse_args()
    short = "cls_nr" if "nonreactive" in args.challenge else "cls_r"
    print(f"{args.challenge}, seed {args.seed}, IDM planner")
    print("| type | max ego dev [m] | " + " | ".join(METRICS.values()) + " | step ms nuPlan / ours |")
    print("|" + "---|" * (len(METRICS) + 3))
    agree = total = 0
    with tempfile.TemporaryDirectory() as out:
        for scenario_type in SCENARIO_TYPES:
            log = generate(scenario_type, args.seed)
            hist, report, _, metrics = adapter_tests._run_nuplan_simulation(SyntheticScenario(log), args.challenge, Path(out))
            theirs = {k: float(v[0].metric_score) for k, v in metrics.items() if v and v[0].metric_score is not None}
            history = simulate(log, build_planner("idm"), short)
            ours = closed_loop_metrics(history)
            xy = np.array([[s.ego_state.rear_axle.x, s.ego_state.rear_axle.y] for s in hist.data])
            dev = float(np.linalg.norm(xy - history.ego[: len(xy), :2], axis=1).max())
            cells = []
            for key in METRICS:
                a, b = theirs.get(key, float("nan")), ours[key]
                same = abs(a - b) < 1e-3
                agree, total = agree + same, total + 1
                cells.append(f"{a:.3g}" if same else f"**{a:.3g}/{b:.3g}**")
            step_nu = float(np.mean(report.planner_report.compute_trajectory_runtimes) * 1e3)
            step_ours = float(np.nanmean(history.step_times_s) * 1e3)
            print(f"| {scenario_type} | {dev:.1e} | " + " | ".join(cells) + f" | {step_nu:.1f} / {step_ours:.1f} |", flush=True)
    print(f"\n{agree} of {total} sub-metric values agree within 1e-3")


if __name__ == "__main__":
    main()
