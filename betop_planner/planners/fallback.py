"""The safety net every learned or rule-based planner shares: a step that raises falls back to a
brake and the report says why, so a planner inside a simulation never crashes it."""

from __future__ import annotations

import abc
from typing import Callable, Dict, List

from betop_planner.planners.interface import AbstractPlanner, PlannerInput, Trajectory
from betop_planner.scene import Scene

MAX_RECORDED_FALLBACKS = 20  # the report keeps the first reasons; the count is always complete


class FallbackGuard:
    """Runs a planning step and, when it raises, returns the fallback trajectory instead.

    :param strict: re-raise instead of falling back (debugging / tests).
    :param max_recorded: how many reasons the report keeps.
    """

    def __init__(self, strict: bool = False, max_recorded: int = MAX_RECORDED_FALLBACKS) -> None:
        self.strict = strict
        self.max_recorded = max_recorded
        self.count = 0
        self.records: List[Dict[str, object]] = []

    def reset(self) -> None:
        """Forget the fallbacks of a previous scenario."""
        self.count, self.records = 0, []

    def run(self, iteration: int, plan: Callable[[], Trajectory], fallback: Callable[[], Trajectory]) -> Trajectory:
        """:param iteration: simulation iteration (for the report). :param plan: the planning step.
        :param fallback: the safe trajectory (normally a brake). :return: the plan, or the fallback if it raised."""
        try:
            return plan()
        except Exception as error:  # a planner must not stop the simulation; the report says why
            if self.strict:
                raise
            self.count += 1
            if len(self.records) < self.max_recorded:
                self.records.append({"iteration": int(iteration), "reason": f"{type(error).__name__}: {error}"})
            return fallback()

    def report(self) -> Dict[str, object]:
        """:return: ``num_fallbacks`` and the first recorded ``fallbacks``."""
        return {"num_fallbacks": self.count, "fallbacks": list(self.records)}


class GuardedPlanner(AbstractPlanner):
    """A planner whose every step is timed and guarded: subclasses write ``_plan`` and ``_braking``.

    Subclasses set ``self._map`` in ``initialize`` (None before), ``self._timer`` (a
    :class:`~betop_planner.planners.baselines.StepTimer`) and ``self._guard`` (a :class:`FallbackGuard`).
    """

    @abc.abstractmethod
    def _plan(self, scene: Scene) -> Trajectory:
        """:param scene: the present scene. :return: the plan (may raise: the guard brakes instead)."""

    @abc.abstractmethod
    def _braking(self, scene: Scene) -> Trajectory:
        """:param scene: the present scene. :return: the fallback brake."""

    def compute_planner_trajectory(self, current_input: PlannerInput) -> Trajectory:
        """:param current_input: the scene. :return: the plan, or a brake when planning raised."""
        if self._map is None:
            raise RuntimeError(f"{type(self).__name__}.initialize() must be called before compute_planner_trajectory()")
        self._timer.start()
        scene = current_input.scene
        try:
            return self._guard.run(current_input.iteration, lambda: self._plan(scene), lambda: self._braking(scene))
        finally:
            self._timer.stop()
