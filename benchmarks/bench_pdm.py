"""Step latency of PDM-Closed (p50 / p95) on synthetic scenarios, with the IDM planner as baseline.

Both planners are stepped over the same logged scenes (open loop over the log: each step gets the
expert's history), so the ratio compares planners, not trajectories. Target: PDM-Closed p50 <= 30 ms
on the project's 2 cores.

Usage::

    python benchmarks/bench_pdm.py --types cut_in stop_and_go unprotected_left_turn --seed 10000 --every 5
"""

from __future__ import annotations

import argparse
import os
from typing import Dict

import numpy as np
from timing import planner_step_times_ms

from betop_planner.planners.idm_planner import IDMPlanner
from betop_planner.planners.pdm import PDMClosedPlanner
from betop_planner.scenarios.generator import generate


def main() -> None:
    """Run the benchmark and print the latency table."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--types", nargs="+", default=["cut_in", "stop_and_go", "unprotected_left_turn"])
    parser.add_argument("--seed", type=int, default=10000)
    parser.add_argument("--every", type=int, default=5, help="plan every n-th iteration")
    parser.add_argument("--repeats", type=int, default=2, help="passes over the scenes (the first warms caches)")
    args = parser.parse_args()
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:  # pragma: no cover
        pass
    logs = [generate(t, args.seed) for t in args.types]
    results: Dict[str, np.ndarray] = {}
    pdm = PDMClosedPlanner()
    for name, planner in (("idm", IDMPlanner()), ("pdm_closed", pdm)):
        for _ in range(args.repeats):
            results[name] = planner_step_times_ms(planner, logs, args.every)
    print(f"cpus={os.cpu_count()} scenarios={[log.scenario_id for log in logs]} steps/planner={len(results['idm'])}")
    for name, t in results.items():
        print(f"{name:>11}: p50 {np.percentile(t, 50):7.2f} ms  p95 {np.percentile(t, 95):7.2f} ms  max {t.max():7.2f} ms")
    ratio = np.percentile(results["pdm_closed"], 50) / np.percentile(results["idm"], 50)
    print(f"pdm_closed / idm p50 ratio: {ratio:.1f}x")
    report = pdm.generate_planner_report()
    stages = ("forecast", "proposals", "simulation", "scoring")
    print("pdm_closed stage means (ms): " + ", ".join(f"{k}={report[f'{k}_mean_ms']:.2f}" for k in stages))


if __name__ == "__main__":
    main()
