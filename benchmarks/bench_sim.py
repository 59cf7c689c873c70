"""Closed-loop simulation cost: one 15 s scenario (150 iterations, 149 planner calls) per run.

Prints the median wall and CPU time of a full run for the IDM planner (target <= 2 s on one core) with
the constant-velocity planner measured in the same process as the simulator-only baseline, per
challenge. Scenario generation is excluded (logs are built first).

    python benchmarks/bench_sim.py [--runs 5] [--scenarios cut_in:10000,signalized_intersection:10000]
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")  # one core, as the target says
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from betop_planner.planners.registry import build_planner  # noqa: E402
from betop_planner.scenarios import generate  # noqa: E402
from betop_planner.scenarios.suites import parse_scenarios  # noqa: E402
from betop_planner.sim.engine import simulate  # noqa: E402


def main() -> None:
    """Run the benchmark and print a table."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--scenarios", default="cut_in:10000,signalized_intersection:10000,stop_and_go:10000")
    args = parser.parse_args()
    logs = [generate(t, s) for t, s in parse_scenarios(args.scenarios)]
    print(f"{len(logs)} scenarios x {args.runs} runs, median seconds per 150-iteration scenario (wall / cpu)")
    print(f"load average at start: {os.getloadavg()[0]:.2f}")
    print(f"{'challenge':<32} {'constant_velocity':>18} {'idm':>14} {'ratio (cpu)':>12}")
    for challenge in ("closed_loop_nonreactive_agents", "closed_loop_reactive_agents", "open_loop_boxes"):
        wall, cpu = {}, {}
        for name in ("constant_velocity", "idm"):
            w, c = [], []
            for _ in range(args.runs):
                for log in logs:
                    start, start_cpu = time.perf_counter(), time.process_time()
                    simulate(log, build_planner(name), challenge)
                    w.append(time.perf_counter() - start)
                    c.append(time.process_time() - start_cpu)
            wall[name], cpu[name] = float(np.median(w)), float(np.median(c))
        cv, idm = "constant_velocity", "idm"
        print(f"{challenge:<32} {wall[cv]:>8.3f} / {cpu[cv]:<7.3f} {wall[idm]:>6.3f} / {cpu[idm]:<6.3f} {cpu[idm] / cpu[cv]:>10.2f}")


if __name__ == "__main__":
    main()
