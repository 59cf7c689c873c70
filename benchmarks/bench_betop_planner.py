"""Step latency of the BeTop planner (features + BeTopNet + scoring), p50 / p95, with PDM-Closed in the same run.

The model is BeTopNet at the paper's sizes with random weights (``--model paper``, the default;
the cost does not depend on the weights) or the shipped checkpoint (``--model shipped``, the
planner of the README's main job). Every planner steps over the same logged scenes (open loop
over the log), interleaved: each pass drives every scenario with every planner in turn before
the next scenario, so that the machine's drift over a run (its speed moved by 10-20% within an
hour on 2026-12-22) falls on all planners alike. The first pass warms up and is not reported
(unless it is the only one). Besides the pooled p50, the ratio BeTop / PDM-Closed is given per
(pass, scenario) pair, as its median and quartiles, and per scenario: the scenarios differ far
more than the passes (0.65-1.9 over the eleven types on 2026-12-25), so the default runs one
scenario of every type (0.13.0's three types put the median wherever their middle one fell);
``betop_no_rollout_terms`` is the same model with the
scorer's terms on the tracked rollout off (``cost.drivable_weight=0 cost.pdm_weight=0``, 0.6.x's
scorer), ``betop_no_pdm_term`` with only the PDM term off (0.7.0's scorer) and
``betop_no_brake_candidates`` without the braked and centreline candidates (0.8.0's planner) and
``betop_no_centreline_candidates`` without the centreline candidates (0.9.3's planner), so their
costs are measured in the same run. ``betop_pdm`` is PDM-Closed with the same network as its motion
model (BeTop-PDM). The imminent-collision check is off so every step runs the scorer (random
predictions would often trigger the brake and skip scoring).

``--forward-kernels`` adds the third ratio of issue 38's targets, in the same run: the paper-size
planner forward (random weights, batch 1, 33 agents all decoded, 64 polylines, ``--forward-threads``)
against the time it spends inside its matrix-product and attention kernels (profiler self time of
``bench_model.PRODUCT_KERNELS``), in paired rounds (:func:`forward_kernel_ms`). The network's share (BeTop's features
and forward, mean per step, over PDM-Closed's p50, per pass and scenario) is the BeTop ratio the
planner would have with a scorer that cost nothing.

Targets (issue 38): BeTop / PDM-Closed <= 1.0, BeTop-PDM / PDM-Closed <= 1.3 (per-pair medians,
shipped model, one thread), paper-size forward / kernels <= 1.3. The absolute 40 ms target of
earlier versions is the machine's, the ratios are the planner's.

Usage::

    python benchmarks/bench_betop_planner.py --model shipped --threads 1 --repeats 3 --forward-kernels --forward-threads 1
    python benchmarks/bench_betop_planner.py --threads 2 --types cut_in stop_and_go unprotected_left_turn --every 10
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Dict, List, Tuple

import numpy as np
import torch
from timing import median_ms, planner_step_times_ms

from betop_planner.common.allocator import retain_freed_memory  # noqa: E402
from betop_planner.features.spec import FeatureSpec  # noqa: E402
from betop_planner.model import BeTopNet, ModelConfig  # noqa: E402
from betop_planner.planners.betop.config import BeTopPlannerConfig, SafetyConfig, SelectionConfig, updated  # noqa: E402
from betop_planner.planners.betop.inference import BeTopInference  # noqa: E402
from betop_planner.planners.betop.motion_model import BeTopMotionModel  # noqa: E402
from betop_planner.planners.betop.planner import BeTopPlanner  # noqa: E402
from betop_planner.planners.betop_pdm import BeTopPDMPlanner  # noqa: E402
from betop_planner.planners.interface import AbstractPlanner  # noqa: E402
from betop_planner.planners.pdm import PDMClosedPlanner  # noqa: E402
from betop_planner.scenarios.catalog import SCENARIO_TYPES  # noqa: E402
from betop_planner.scenarios.generator import generate  # noqa: E402

# the planners whose step is reported as a ratio to PDM-Closed's, with issue 38's targets
RATIO_PLANNERS = {"betop": 1.0, "betop_pdm": 1.3}
FORWARD_KERNEL_TARGET = 1.3
# the forward / kernels ratio's inputs (bench_model.py's planning sizes)
FORWARD_AGENTS, FORWARD_POLYLINES = 33, 64


def main() -> None:
    """Run the benchmark and print the latency table."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--types", nargs="+", default=list(SCENARIO_TYPES), help="scenario types (default: all eleven)")
    parser.add_argument("--seed", type=int, default=10000)
    parser.add_argument("--every", type=int, default=10, help="plan every n-th iteration")
    parser.add_argument("--repeats", type=int, default=2, help="passes over the scenes (the first is a warm-up when there are several)")
    parser.add_argument("--model", default="paper", choices=["paper", "shipped"], help="paper-size random weights, or the shipped checkpoint")
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    parser.add_argument("--scoring", default="contingency", choices=["contingency", "pdm"])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--forward-kernels", action="store_true", help="also the paper-size planner forward / its product kernels")
    parser.add_argument("--forward-threads", type=int, default=2, help="torch threads of the forward / kernels ratio")
    parser.add_argument("--forward-runs", type=int, default=20, help="timed forwards of that ratio")
    args = parser.parse_args()
    torch.manual_seed(0)
    logs = [generate(t, args.seed) for t in args.types]
    cfg = BeTopPlannerConfig(
        num_threads=args.threads, device=args.device, selection=SelectionConfig(scoring=args.scoring), safety=SafetyConfig(imminent_distance=0.0)
    )
    if args.model == "shipped":
        model = BeTopInference.from_checkpoint("shipped", FeatureSpec(), args.device, args.threads).model
    else:
        model = BeTopNet(ModelConfig())
    variants = {
        "betop_no_rollout_terms": dict(cost={"drivable_weight": 0.0, "pdm_weight": 0.0}),
        "betop_no_pdm_term": dict(cost={"pdm_weight": 0.0}),
        "betop_no_brake_candidates": dict(candidates={"braked": 0, "centreline": 0}),
        "betop_no_centreline_candidates": dict(candidates={"centreline": 0}),
        "betop": {},
    }
    # one model runner per planner (each caches its last scene's outputs), all on the same weights
    planners: Dict[str, AbstractPlanner] = {"pdm_closed": PDMClosedPlanner()}
    planners["betop_pdm"] = BeTopPDMPlanner(None, BeTopMotionModel(BeTopInference(model, FeatureSpec(), args.device, args.threads)))
    planners.update({name: BeTopPlanner(updated(cfg, **kw), model=model) for name, kw in variants.items()})
    betop = planners["betop"]
    samples: Dict[str, List[np.ndarray]] = {name: [] for name in planners}
    paired: Dict[str, List[float]] = {name: [] for name in RATIO_PLANNERS}  # p50 / PDM-Closed's per (pass, scenario)
    by_scenario: Dict[str, Dict[str, List[float]]] = {name: {log.scenario_id: [] for log in logs} for name in RATIO_PLANNERS}
    network: List[float] = []  # BeTop's features + forward, mean per step / PDM-Closed's p50, per (pass, scenario)
    for rep in range(args.repeats):
        for log in logs:
            times = {name: planner_step_times_ms(planner, [log], args.every) for name, planner in planners.items()}
            if rep == 0 and args.repeats > 1:
                continue  # warm-up
            for name, t in times.items():
                samples[name].append(t)
            for name in RATIO_PLANNERS:
                paired[name].append(float(np.median(times[name]) / np.median(times["pdm_closed"])))
                by_scenario[name][log.scenario_id].append(paired[name][-1])
            stages = betop.generate_planner_report()  # this scenario's (the planner resets them per scenario)
            network.append((stages["features_mean_ms"] + stages["inference_mean_ms"]) / float(np.median(times["pdm_closed"])))
    results = {name: np.concatenate(t) for name, t in samples.items()}
    report = betop.generate_planner_report()
    print(
        f"cpus={os.cpu_count()} torch_threads={torch.get_num_threads()} device={args.device} scoring={args.scoring} "
        f"model={args.model} scenarios={[log.scenario_id for log in logs]} steps/planner={len(results['betop'])}"
    )
    for name, t in results.items():
        print(f"{name:31s} p50 {np.percentile(t, 50):7.1f} ms  p95 {np.percentile(t, 95):7.1f} ms  mean {t.mean():7.1f} ms")
    for name, target in RATIO_PLANNERS.items():
        ratio = np.percentile(results[name], 50) / np.percentile(results["pdm_closed"], 50)
        q1, med, q3 = np.percentile(paired[name], [25, 50, 75])
        print(
            f"{name} / pdm_closed p50 ratio {ratio:.2f} pooled; per (pass, scenario) median {med:.2f} "
            f"(IQR {q1:.2f}-{q3:.2f}, n={len(paired[name])}); target <= {target}: {'met' if med <= target else 'NOT met'}"
        )
    for name in RATIO_PLANNERS:  # the spread the median is taken over: the scenarios differ more than the passes
        spread = ", ".join(f"{sid} {np.median(r):.2f}" for sid, r in by_scenario[name].items())
        print(f"{name} / pdm_closed by scenario (median over passes): {spread}")
    print(
        "betop stages (last scenario): "
        + ", ".join(f"{s} mean {report[f'{s}_mean_ms']:.1f} / p95 {report[f'{s}_p95_ms']:.1f} ms" for s in ("features", "inference", "scoring"))
    )
    # what the network alone costs of PDM-Closed's step: the BeTop / PDM-Closed ratio with a scorer for free
    q1, med, q3 = np.percentile(network, [25, 50, 75])
    print(f"betop features + network alone / pdm_closed p50: median {med:.2f} (IQR {q1:.2f}-{q3:.2f}, n={len(network)})")
    if args.forward_kernels:
        forward, kernels, ratio = forward_kernel_ms(args.forward_threads, args.forward_runs)
        print(
            f"paper-size planner forward (batch 1, 33 agents all decoded, 64 polylines, {args.forward_threads} threads) "
            f"{forward:.1f} ms, its product kernels {kernels:.1f} ms (medians): per-round ratio median {ratio:.2f}; "
            f"target <= {FORWARD_KERNEL_TARGET}: {'met' if ratio <= FORWARD_KERNEL_TARGET else 'NOT met'}"
        )


def forward_kernel_ms(threads: int, runs: int) -> Tuple[float, float, float]:
    """The paper-size planner forward and the time it spends in its product kernels, in paired rounds.

    Each round times three forwards (their median), then profiles one and sums the self time of
    its matrix-product and attention kernels (``bench_model.PRODUCT_KERNELS``): the two halves of a
    round see the same machine, whose speed drifts by tens of percent over a minute on shared cores.
    The model runner's allocator setting (``common/allocator.py``) is made first, as the planner's
    runner makes it.

    :param threads: torch threads while measuring (restored after).
    :param runs: rounds.
    :return: (median forward ms, median kernel ms, median per-round forward / kernels).
    """
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # bench_model's random batches live with the tests
    from bench_model import product_kernel_ms
    from model_fixtures import random_batch

    retain_freed_memory()
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        model = BeTopNet(ModelConfig()).eval()
        batch = random_batch(1, FORWARD_AGENTS, FORWARD_POLYLINES, seed=1, valid_agents=FORWARD_AGENTS, valid_polylines=FORWARD_POLYLINES)
        forwards, kernels = [], []
        with torch.inference_mode():
            for _ in range(runs):
                forwards.append(median_ms(lambda: model(batch, all_layers=False), 3, warmup=3 if not forwards else 0)[0])
                kernels.append(product_kernel_ms(model, batch, 1, warmup=0, all_layers=False))
        ratios = np.asarray(forwards) / np.asarray(kernels)
        return float(np.median(forwards)), float(np.median(kernels)), float(np.median(ratios))
    finally:
        torch.set_num_threads(before)


if __name__ == "__main__":
    main()
