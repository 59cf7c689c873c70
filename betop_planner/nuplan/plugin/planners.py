"""nuPlan ``AbstractPlanner`` wrapping any core planner from the registry.

Each step: nuPlan history buffer -> core :class:`Scene` (conversions + a cached map region) ->
core planner -> core :class:`Trajectory` -> ``InterpolatedTrajectory``. A core planner that raises
or returns an unusable plan is replaced for that step by an emergency brake (the reason is kept
in the report): nuPlan's simulation never sees the exception.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Dict, List, Mapping, Optional, Type

import numpy as np
from nuplan.planning.simulation.observation.observation_type import DetectionsTracks, Observation
from nuplan.planning.simulation.planner.abstract_planner import AbstractPlanner, PlannerInitialization, PlannerInput
from nuplan.planning.simulation.planner.planner_report import PlannerReport
from nuplan.planning.simulation.trajectory.abstract_trajectory import AbstractTrajectory

from betop_planner.common.state import DT, NUM_FUTURE_STEPS
from betop_planner.nuplan.conversions import FrameCache, ego_state_to_array, trajectory_to_interpolated
from betop_planner.nuplan.plugin.map_api import DEFAULT_RADIUS, RoadMapCache
from betop_planner.nuplan.plugin.planner_input import route_in_region, scene_from_planner_input
from betop_planner.planners import interface as core
from betop_planner.planners.registry import build_planner_from
from betop_planner.scene import Scene
from betop_planner.sim.engine import emergency_brake_trajectory

REGION_MARGIN = 80.0  # [m] rebuild the map region before ego gets this close to its edge
MAX_RECORDED_FAILURES = 20


@dataclass(frozen=True)
class CorePlannerReport(PlannerReport):
    """Runtimes of the wrapped planner, split into conversion and the core planner itself [s].

    :param conversion_runtimes: nuPlan -> core scene and core -> nuPlan trajectory, per step.
    :param core_planner_runtimes: the core planner's compute_planner_trajectory, per step.
    :param num_fallbacks: steps answered by the emergency brake (summary statistics only cover lists).
    """

    conversion_runtimes: List[float] = field(default_factory=list)
    core_planner_runtimes: List[float] = field(default_factory=list)
    fallback_reasons: List[str] = field(default_factory=list, compare=False)

    def compute_summary_statistics(self) -> Dict[str, float]:
        """Summary statistics of the runtime lists (the reasons are text), plus the fallback count."""
        summary = {}
        for name in ("compute_trajectory_runtimes", "conversion_runtimes", "core_planner_runtimes"):
            values = np.asarray(getattr(self, name), dtype=np.float64)
            for stat, fn in (("mean", np.mean), ("median", np.median), ("std", np.std)):
                summary[f"{name}_{stat}"] = float(fn(values)) if len(values) else float("nan")
        summary["num_fallbacks"] = float(len(self.fallback_reasons))
        return summary


class CorePlannerAdapter(AbstractPlanner):
    """Runs a registered core planner inside nuPlan's simulator.

    :param planner_name: registry name (``"idm"``, ``"constant_velocity"``, later ``"pdm_closed"`` / ``"betop"``).
    :param planner_params: keyword options of that planner.
    :param map_radius: [m] radius of the map region handed to the core planner.
    """

    #: build the core planner when the planner is initialised, in the process that runs it, and
    #: leave it out of pickles. nuPlan builds every scenario's planner in the main process and ships
    #: it to its workers (Ray, process pools): a planner that holds a model would carry it through
    #: every pickle. Subclasses with a heavy core (a network) set it.
    lazy_core: bool = False

    def __init__(self, planner_name: str, planner_params: Optional[Mapping[str, Any]] = None, map_radius: float = DEFAULT_RADIUS) -> None:
        self._planner_name = str(planner_name)
        self._params = dict(planner_params or {})
        self._core_instance: Optional[core.AbstractPlanner] = None if self.lazy_core else self._build_core()
        self._maps = RoadMapCache(radius=map_radius)
        self._init: Optional[PlannerInitialization] = None
        self._region = None
        self._initialized_region = None
        self._frames = FrameCache()
        self._conversion_s: List[float] = []
        self._core_s: List[float] = []
        self._failures: List[str] = []

    def _build_core(self) -> core.AbstractPlanner:
        """:return: a fresh core planner from the registry name and options."""
        # a mistyped option is named where nuPlan's config holds it
        planner = build_planner_from(self._planner_name, self._params, f"planner.{self.name()}.planner_params")
        if getattr(planner, "requires_scenario", False):
            raise ValueError(f"core planner '{self._planner_name}' reads the scenario log; it cannot run behind nuPlan's planner API")
        return planner

    @property
    def _core(self) -> core.AbstractPlanner:
        """The core planner, built on first use (see :attr:`lazy_core`)."""
        if self._core_instance is None:
            self._core_instance = self._build_core()
        return self._core_instance

    def __getstate__(self) -> Dict[str, Any]:
        """Pickled state; a lazy core is rebuilt where the planner is unpickled."""
        state = self.__dict__.copy()
        if self.lazy_core:
            state["_core_instance"] = None
        return state

    # ------------------------------------------------------------------ AbstractPlanner
    def name(self) -> str:
        """Inherited, see superclass."""
        return f"betop_core_{self._planner_name}"

    def observation_type(self) -> Type[Observation]:
        """Inherited, see superclass."""
        return DetectionsTracks  # type: ignore[return-value]

    def initialize(self, initialization: PlannerInitialization) -> None:
        """Inherited, see superclass. The core planner is initialised at the first step, once ego's
        position tells which map region to convert."""
        self._init = initialization
        self._core  # noqa: B018 - a lazy core is built here, not inside the first step's timing
        self._region = None
        self._initialized_region = None
        self._frames = FrameCache()
        self._conversion_s, self._core_s, self._failures = [], [], []

    def compute_planner_trajectory(self, current_input: PlannerInput) -> AbstractTrajectory:
        """Inherited, see superclass."""
        if self._init is None:
            raise RuntimeError(f"planner '{self.name()}' was not initialized")
        current = current_input.history.current_state[0]
        tick = time.perf_counter()
        scene: Optional[Scene] = None
        try:
            scene = self._scene(current_input)
        except Exception as exc:  # noqa: BLE001 - conversion bugs must not stop nuPlan's run
            self._record(f"iteration {current_input.iteration.index}: scene conversion raised {type(exc).__name__}: {exc}")
        convert_s = time.perf_counter() - tick
        plan: Optional[core.Trajectory] = None
        core_s = 0.0
        if scene is not None:
            tick = time.perf_counter()
            try:
                plan = self._core.compute_planner_trajectory(core.PlannerInput(iteration=scene.iteration, scene=scene))
                if not isinstance(plan, core.Trajectory):
                    raise TypeError(f"returned {type(plan).__name__}, not a Trajectory")
                plan.validate()
            except Exception as exc:  # noqa: BLE001 - a planner bug is answered by braking
                self._record(f"iteration {current_input.iteration.index}: core planner raised {type(exc).__name__}: {exc}")
                plan = None
            core_s = time.perf_counter() - tick
        tick = time.perf_counter()
        if plan is None:
            ego_row = ego_state_to_array(current)
            plan = emergency_brake_trajectory(ego_row, current_input.iteration.index * DT, NUM_FUTURE_STEPS)
        out = trajectory_to_interpolated(plan, current.time_point)
        self._conversion_s.append(convert_s + time.perf_counter() - tick)
        self._core_s.append(core_s)
        return out

    def generate_planner_report(self, clear_stats: bool = True) -> PlannerReport:
        """Inherited, see superclass: adds conversion / core runtimes and fallback reasons."""
        report = CorePlannerReport(
            compute_trajectory_runtimes=list(self._compute_trajectory_runtimes),
            conversion_runtimes=list(self._conversion_s),
            core_planner_runtimes=list(self._core_s),
            fallback_reasons=list(self._failures),
        )
        if clear_stats:
            self._compute_trajectory_runtimes = []
            self._conversion_s, self._core_s = [], []
        return report

    # ------------------------------------------------------------------ helpers
    @property
    def fallback_reasons(self) -> List[str]:
        """:return: why steps fell back to the emergency brake (first :data:`MAX_RECORDED_FAILURES`)."""
        return list(self._failures)

    @property
    def map_cache(self) -> RoadMapCache:
        """:return: the region cache (for diagnostics)."""
        return self._maps

    def _record(self, reason: str) -> None:
        if len(self._failures) < MAX_RECORDED_FAILURES:
            self._failures.append(reason)

    def _scene(self, current_input: PlannerInput) -> Scene:
        """nuPlan planner input -> core scene; (re)initialises the core planner when the map region changes."""
        assert self._init is not None
        history = current_input.history
        ego = ego_state_to_array(history.current_state[0])  # [EgoIndex.SIZE] the present state
        route = tuple(self._init.route_roadblock_ids)
        if self._region is None or not self._region.covers(ego[:2], REGION_MARGIN):
            self._region = self._maps.region(self._init.map_api, ego[:2], route)
        route = route_in_region(route, self._region)
        if self._region is not self._initialized_region:
            self._initialized_region = self._region
            goal = self._init.mission_goal
            self._core.initialize(
                core.PlannerInitialization(
                    map=self._region.road_map,
                    route_roadblock_ids=route,
                    mission_goal=np.array([goal.x, goal.y, goal.heading]) if goal is not None else ego[:3].copy(),
                    scenario_id=self.name(),
                )
            )
        # the core simulator's view: the whole buffer on nuPlan's iteration clock, the held region
        # and the route the core planner was initialised with, so both simulators score one run
        return scene_from_planner_input(
            current_input,
            self._init,
            self.name(),
            num_history=None,
            time_base="iteration",
            region=self._region,
            filter_route=True,
            frame_cache=self._frames,
        )


class BetopCoreIDMPlanner(CorePlannerAdapter):
    """The core IDM baseline behind nuPlan's planner API (``planner=betop_core_idm``).

    :param planner_params: options of the core IDM planner.
    :param map_radius: [m] map region radius.
    """

    def __init__(self, planner_params: Optional[Mapping[str, Any]] = None, map_radius: float = DEFAULT_RADIUS) -> None:
        super().__init__("idm", planner_params, map_radius)
