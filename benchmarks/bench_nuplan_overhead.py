"""Conversion overhead of running BeTop inside nuPlan's simulator, against our own simulator.

Both sides run the same synthetic scenario closed loop with non-reactive agents (CLS-NR, every
step) and the shipped BeTopNet checkpoint:

- nuPlan: ``betop_planner.nuplan.plugin.betop_planners.NuPlanBeTopPlanner`` in the devkit's ``Simulation``
  (configs composed from the devkit's ``+simulation=closed_loop_nonreactive_agents``); the step time
  is nuPlan's ``compute_trajectory`` runtime from the planner report, which contains the
  nuPlan -> core scene and core -> nuPlan trajectory conversions (``conversion_runtimes``).
- core: ``build_planner("betop")`` in ``betop_planner.sim.engine.simulate(log, planner, "cls_nr")``;
  the step time is ``history.step_times_s``.

The overhead ratio is nuPlan-step / core-step (medians). Each figure is the median over ``--runs``
runs. The two closed loops need not drive the same trajectory (different controllers' numerics),
so per-step times are compared as distributions, not step by step.

Needs the nuPlan devkit (run it with the devkit's interpreter)::

    <devkit venv>/bin/python benchmarks/bench_nuplan_overhead.py --scenario cut_in:10000 --runs 3 --threads 1
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Sequence, Tuple

import numpy as np

REPO_ROOT = Path(__file__).resolve().parents[1]
NUPLAN_EXPERIMENT = "closed_loop_nonreactive_agents"
CORE_CHALLENGE = "cls_nr"
P95 = 95.0
MS_PER_S = 1e3


@dataclass(frozen=True)
class RunTimes:
    """Per-step times of one closed-loop run.

    :param step_ms: [S] planner step times (nuPlan: compute_trajectory; core: planner call).
    :param conversion_ms: [S] nuPlan wrapper's conversion time per step (empty for the core run).
    :param wrapped_ms: [S] the wrapped core planner's own call inside the nuPlan step (empty for the core run).
    :param wall_s: wall time of the whole simulation (setup excluded).
    """

    step_ms: np.ndarray
    conversion_ms: np.ndarray
    wrapped_ms: np.ndarray
    wall_s: float


def parse_scenario(text: str) -> Tuple[str, int]:
    """Parse ``type:seed``.

    :param text: e.g. ``"cut_in:10000"``.
    :return: (scenario type, seed).
    """
    name, sep, seed = text.partition(":")
    if not sep or not name or not seed.strip().lstrip("-").isdigit():
        raise argparse.ArgumentTypeError(f"--scenario must be TYPE:SEED (e.g. cut_in:10000), got '{text}'")
    return name, int(seed)


def require_devkit() -> None:
    """Exit with a clear message when the nuPlan devkit (and its runtime dependencies) cannot be imported."""
    missing = []
    for module in ("nuplan", "geopandas"):
        try:
            importlib.import_module(module)
        except ImportError:
            missing.append(module)
    if missing:
        sys.exit(
            f"bench_nuplan_overhead: the nuPlan devkit is required but {missing} cannot be imported by "
            f"{sys.executable}; run it with the devkit's interpreter (see docs/nuplan.md), e.g. "
            f"<devkit venv>/bin/python {Path(__file__).name}"
        )


def _compose_nuplan_config(threads: int, output_dir: Path):  # type: ignore[no-untyped-def]
    """:return: the devkit's simulation config for CLS-NR with ``planner=betop`` (shipped checkpoint)."""
    from hydra import compose, initialize_config_module
    from hydra.core.global_hydra import GlobalHydra

    if str(REPO_ROOT) not in sys.path:
        sys.path.insert(0, str(REPO_ROOT))  # the Hydra search-path plugin lives in hydra_plugins/ at the repo root
    GlobalHydra.instance().clear()
    initialize_config_module("nuplan.planning.script.config.simulation", version_base=None)
    try:
        return compose(
            "default_simulation",
            overrides=[
                f"+simulation={NUPLAN_EXPERIMENT}",
                "planner=betop",
                f"planner.betop.num_threads={threads}",
                "worker=sequential",
                f"output_dir={output_dir}",
            ],
        )
    finally:
        GlobalHydra.instance().clear()


def run_nuplan(scenario_type: str, seed: int, threads: int, output_dir: Path) -> RunTimes:
    """One CLS-NR run of NuPlanBeTopPlanner in the devkit's Simulation.

    :param scenario_type: synthetic scenario type.
    :param seed: its seed.
    :param threads: torch CPU threads of the planner.
    :param output_dir: the config's output_dir (nothing is written there without callbacks).
    :return: the run's step and conversion times.
    """
    from hydra.utils import instantiate
    from nuplan.planning.simulation.runner.simulations_runner import SimulationRunner

    from betop_planner.nuplan.plugin.simulation_setup import simulation_from_config
    from betop_planner.nuplan.world.scenario import SyntheticScenario

    cfg = _compose_nuplan_config(threads, output_dir)
    scenario = SyntheticScenario.from_reference(scenario_type, seed)
    planner = instantiate(cfg.planner.betop)
    simulation = simulation_from_config(cfg, scenario)
    t0 = time.perf_counter()
    report = SimulationRunner(simulation, planner).run()
    wall = time.perf_counter() - t0
    if not report.succeeded:
        raise RuntimeError(f"nuPlan simulation of {scenario_type}:{seed} failed: {report.error_message}")
    planner_report = report.planner_report
    return RunTimes(
        step_ms=np.asarray(planner_report.compute_trajectory_runtimes, dtype=float) * MS_PER_S,
        conversion_ms=np.asarray(planner_report.conversion_runtimes, dtype=float) * MS_PER_S,
        wrapped_ms=np.asarray(planner_report.core_planner_runtimes, dtype=float) * MS_PER_S,
        wall_s=wall,
    )


def run_core(scenario_type: str, seed: int, threads: int) -> RunTimes:
    """One CLS-NR run of the core BeTop planner in our simulator.

    :param scenario_type: synthetic scenario type.
    :param seed: its seed.
    :param threads: torch CPU threads of the planner.
    :return: the run's step times (no conversion).
    """
    from betop_planner.planners.registry import build_planner
    from betop_planner.scenarios import generate
    from betop_planner.sim.engine import simulate

    log = generate(scenario_type, seed)
    planner = build_planner("betop", num_threads=threads)
    t0 = time.perf_counter()
    history = simulate(log, planner, CORE_CHALLENGE)
    wall = time.perf_counter() - t0
    return RunTimes(step_ms=np.asarray(history.step_times_s, dtype=float) * MS_PER_S, conversion_ms=np.zeros(0), wrapped_ms=np.zeros(0), wall_s=wall)


def summarize(runs: Sequence[RunTimes]) -> Dict[str, float]:
    """Per-run statistics, each reduced by the median over runs.

    :param runs: runs of one simulator.
    :return: steps, step / conversion / wrapped-core median and p95 [ms] (NaN where a run has none), wall [s].
    """
    if not runs:
        raise ValueError("summarize: no runs")

    def over_runs(values: List[float]) -> float:
        return float(np.median(values))

    def stat(arr: np.ndarray, q: float) -> float:
        return float(np.percentile(arr, q)) if arr.size else float("nan")

    return {
        "steps": over_runs([r.step_ms.size for r in runs]),
        "step_p50_ms": over_runs([stat(r.step_ms, 50.0) for r in runs]),
        "step_p95_ms": over_runs([stat(r.step_ms, P95) for r in runs]),
        "conversion_p50_ms": over_runs([stat(r.conversion_ms, 50.0) for r in runs]),
        "conversion_p95_ms": over_runs([stat(r.conversion_ms, P95) for r in runs]),
        "wrapped_p50_ms": over_runs([stat(r.wrapped_ms, 50.0) for r in runs]),
        "wrapped_p95_ms": over_runs([stat(r.wrapped_ms, P95) for r in runs]),
        "wall_s": over_runs([r.wall_s for r in runs]),
    }


def main(argv: Sequence[str] = ()) -> None:
    """Run both simulators ``--runs`` times and print the latency table.

    :param argv: command-line arguments (empty: ``sys.argv``).
    """
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenario", type=parse_scenario, default=("cut_in", 10000), help="TYPE:SEED")
    parser.add_argument("--runs", type=int, default=3, help="runs per simulator (figures are medians over runs)")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    args = parser.parse_args(list(argv) or None)
    if args.runs < 1 or args.threads < 1:
        parser.error("--runs and --threads must be >= 1")
    require_devkit()
    import tempfile

    import torch

    torch.set_num_threads(args.threads)
    scenario_type, seed = args.scenario
    nuplan_runs: List[RunTimes] = []
    core_runs: List[RunTimes] = []
    with tempfile.TemporaryDirectory(prefix="bench_nuplan_overhead_") as tmp:
        # alternate the simulators so a load change on the machine hits both alike
        for _ in range(args.runs):
            core_runs.append(run_core(scenario_type, seed, args.threads))
            nuplan_runs.append(run_nuplan(scenario_type, seed, args.threads, Path(tmp)))
    nuplan, core = summarize(nuplan_runs), summarize(core_runs)
    print(
        f"scenario={scenario_type}:{seed} challenge=CLS-NR runs={args.runs} torch_threads={torch.get_num_threads()} "
        f"cpus={os.cpu_count()} checkpoint=shipped (medians over runs)"
    )
    for name, s in (("nuplan", nuplan), ("core", core)):
        print(
            f"{name:7s} steps {int(s['steps']):4d}  step p50 {s['step_p50_ms']:7.1f} ms  p95 {s['step_p95_ms']:7.1f} ms"
            f"  sim wall {s['wall_s']:6.1f} s"
        )
    print(f"nuplan conversion per step: p50 {nuplan['conversion_p50_ms']:6.2f} ms  p95 {nuplan['conversion_p95_ms']:6.2f} ms")
    print(f"nuplan wrapped core planner call per step: p50 {nuplan['wrapped_p50_ms']:6.2f} ms  p95 {nuplan['wrapped_p95_ms']:6.2f} ms")
    print(
        f"overhead ratio nuplan-step / core-step: p50 {nuplan['step_p50_ms'] / core['step_p50_ms']:.3f}"
        f"  p95 {nuplan['step_p95_ms'] / core['step_p95_ms']:.3f}"
    )


if __name__ == "__main__":
    main(sys.argv[1:])
