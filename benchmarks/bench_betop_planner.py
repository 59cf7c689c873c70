"""Step latency of the BeTop planner (features + BeTopNet + scoring), p50 / p95, with PDM-Closed in the same run.

The model is BeTopNet at the paper's sizes with random weights (the shipped checkpoint is a
smaller variant; the cost does not depend on the weights). Both planners step over the same
logged scenes (open loop over the log); ``betop_no_rollout_terms`` is the same model with the
scorer's terms on the tracked rollout off (``drivable_weight=0 pdm_cost_weight=0``, 0.6.x's
scorer), ``betop_no_pdm_term`` with only the PDM term off (0.7.0's scorer) and
``betop_no_brake_candidates`` without the braked and centreline candidates (0.8.0's planner) and
``betop_no_centreline_candidates`` without the centreline candidates (0.9.3's planner), so their
costs are measured in the same run. The imminent-collision check is off so every step runs the scorer (random
predictions would often trigger the brake and skip scoring). Target: BeTop p50 <= 40 ms.

Usage::

    python benchmarks/bench_betop_planner.py --threads 2 --types cut_in stop_and_go unprotected_left_turn --every 10
"""

from __future__ import annotations

import argparse
import dataclasses
import os
from typing import Dict

import numpy as np
import torch

from betop_planner.model import BeTopNet, ModelConfig
from betop_planner.planners.betop import BeTopPlanner, BeTopPlannerConfig
from betop_planner.planners.pdm import PDMClosedPlanner
from betop_planner.scenarios.generator import generate
from timing import planner_step_times_ms


def main() -> None:
    """Run the benchmark and print the latency table."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--types", nargs="+", default=["cut_in", "stop_and_go", "unprotected_left_turn"])
    parser.add_argument("--seed", type=int, default=10000)
    parser.add_argument("--every", type=int, default=10, help="plan every n-th iteration")
    parser.add_argument("--repeats", type=int, default=2, help="passes over the scenes (the last is reported)")
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    parser.add_argument("--scoring", default="contingency", choices=["contingency", "pdm"])
    parser.add_argument("--device", default="cpu")
    args = parser.parse_args()
    torch.manual_seed(0)
    logs = [generate(t, args.seed) for t in args.types]
    cfg = BeTopPlannerConfig(scoring=args.scoring, num_threads=args.threads, device=args.device, imminent_distance=0.0)
    model = BeTopNet(ModelConfig())
    betop = BeTopPlanner(cfg, model=model)
    no_rollout = BeTopPlanner(dataclasses.replace(cfg, drivable_weight=0.0, pdm_cost_weight=0.0), model=model)
    no_pdm = BeTopPlanner(dataclasses.replace(cfg, pdm_cost_weight=0.0), model=model)
    no_brake = BeTopPlanner(dataclasses.replace(cfg, brake_candidates=0, centreline_candidates=0), model=model)
    no_line = BeTopPlanner(dataclasses.replace(cfg, centreline_candidates=0), model=model)
    pdm = PDMClosedPlanner()
    results: Dict[str, np.ndarray] = {}
    for name, planner in (("pdm_closed", pdm), ("betop_no_rollout_terms", no_rollout), ("betop_no_pdm_term", no_pdm),
                          ("betop_no_brake_candidates", no_brake), ("betop_no_centreline_candidates", no_line),
                          ("betop", betop)):
        for _ in range(args.repeats):
            results[name] = planner_step_times_ms(planner, logs, args.every)
    report = betop.generate_planner_report()
    print(f"cpus={os.cpu_count()} torch_threads={torch.get_num_threads()} device={args.device} scoring={args.scoring} "
          f"scenarios={[log.scenario_id for log in logs]} steps/planner={len(results['betop'])}")
    for name, t in results.items():
        print(f"{name:31s} p50 {np.percentile(t, 50):7.1f} ms  p95 {np.percentile(t, 95):7.1f} ms  mean {t.mean():7.1f} ms")
    ratio = np.percentile(results["betop"], 50) / np.percentile(results["pdm_closed"], 50)
    print(f"betop / pdm_closed p50 ratio {ratio:.2f}")
    print("betop stages (last pass): " + ", ".join(
        f"{s} mean {report[f'{s}_mean_ms']:.1f} / p95 {report[f'{s}_p95_ms']:.1f} ms" for s in ("features", "inference", "scoring")
    ))
    print(f"betop p50 target 40 ms: {'met' if np.percentile(results['betop'], 50) <= 40.0 else 'NOT met'}")


if __name__ == "__main__":
    main()
