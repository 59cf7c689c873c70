"""The benchmarks' timing helpers: one median timer (wall and CPU time), an interleaved timer for
comparing several calls under a changing machine load, and planner step latency."""

from __future__ import annotations

import statistics
import time
from typing import Callable, Dict, Iterable, List, Tuple

import numpy as np

from betop_planner.planners.interface import AbstractPlanner, PlannerInitialization, PlannerInput
from betop_planner.scene import ScenarioLog


def median_ms(fn: Callable[[], object], runs: int, warmup: int = 1) -> Tuple[float, float]:
    """Median wall time and median CPU time of this process (the steadier number on a shared machine).

    :param fn: work to time.
    :param runs: timed repetitions.
    :param warmup: untimed repetitions first.
    :return: (wall, cpu) medians [ms].
    """
    for _ in range(warmup):
        fn()
    wall: List[float] = []
    cpu: List[float] = []
    for _ in range(runs):
        start_wall, start_cpu = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - start_wall)
        cpu.append(time.process_time() - start_cpu)
    return 1e3 * float(np.median(wall)), 1e3 * float(np.median(cpu))


def interleaved_median_ms(fns: Dict[str, Callable[[], object]], runs: int, warmup: int = 3) -> Dict[str, Dict[str, float]]:
    """Time several calls in turn, run by run, so that a changing machine load hits each alike.

    :param fns: name -> call.
    :param runs: timed rounds (each call once per round).
    :param warmup: untimed rounds first.
    :return: "wall" / "main_thread_cpu" -> name -> median time [ms]. The main thread's CPU time
        leaves out the time other processes held the core (the whole cost with one thread; with
        more, the other threads' work is not in it).
    """
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    wall: Dict[str, List[float]] = {name: [] for name in fns}
    cpu: Dict[str, List[float]] = {name: [] for name in fns}
    for _ in range(runs):
        for name, fn in fns.items():
            start, start_cpu = time.perf_counter(), time.thread_time()
            fn()
            wall[name].append(time.perf_counter() - start)
            cpu[name].append(time.thread_time() - start_cpu)
    return {
        kind: {name: round(1e3 * statistics.median(v), 2) for name, v in times.items()} for kind, times in (("wall", wall), ("main_thread_cpu", cpu))
    }


def planner_step_times_ms(planner: AbstractPlanner, logs: Iterable[ScenarioLog], every: int) -> np.ndarray:
    """Open-loop step latency: each log's scenes replayed to the planner, every n-th iteration.

    :param planner: the planner (initialised here once per log).
    :param logs: scenario logs.
    :param every: plan every n-th iteration.
    :return: [N] wall time of each ``compute_planner_trajectory`` call [ms].
    """
    times: List[float] = []
    for log in logs:
        planner.initialize(PlannerInitialization(log.map, log.route_roadblock_ids, log.mission_goal, log.scenario_id))
        for it in range(0, log.num_iterations - 1, every):
            scene = log.scene_at(it)
            start = time.perf_counter()
            planner.compute_planner_trajectory(PlannerInput(it, scene))
            times.append(time.perf_counter() - start)
    return np.asarray(times) * 1e3
