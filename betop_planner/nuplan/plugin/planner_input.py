"""nuPlan ``PlannerInput`` -> core :class:`Scene`: the one conversion of a simulation step.

Two callers convert planner inputs and differ on purpose, so every difference is a parameter:

- the planner adapter (:class:`betop_planner.nuplan.plugin.planners.CorePlannerAdapter`) hands its core
  planner the whole history buffer at the iteration's time (``index * DT``), on the map region it
  holds until ego nears its edge (the core planner is initialised on that same region), with the
  route cut to the region's roadblocks: the scene our own simulator builds, which is what makes
  nuPlan's metric engine and ours agree on its runs;
- the feature builder (:func:`betop_planner.nuplan.plugin.feature_builder.scene_from_simulation`) keeps
  the last ``num_history + 1`` buffer entries at the core's 0.1 s step and times the scene on the
  buffer's sample interval, as features of a scenario iteration are built, asking its region
  cache for the region around ego on every call and keeping the route as given.
"""

from __future__ import annotations

from typing import Any, List, Literal, Optional, Sequence, Tuple, Type

import numpy as np
from nuplan.common.actor_state.ego_state import EgoState
from nuplan.common.maps.abstract_map import AbstractMap
from nuplan.planning.simulation.planner.abstract_planner import PlannerInitialization, PlannerInput

from betop_planner.common.state import DT
from betop_planner.nuplan.conversions import ConversionError, FrameCache, check_history_lengths, scene_from_nuplan
from betop_planner.nuplan.plugin.map_api import MapRegion, RoadMapCache
from betop_planner.nuplan.plugin.scenario_log import iteration_stride
from betop_planner.scene import Scene

#: how a scene's ``time_s`` is derived from the iteration index
TimeBase = Literal["iteration", "sample_interval"]
TIME_BASES: Tuple[str, ...] = ("iteration", "sample_interval")


def history_window(items: Sequence[Any], sample_interval: Optional[float], num_steps: int) -> List[Any]:
    """The last ``num_steps`` entries of a buffer at the core's 0.1 s step, oldest first.

    :param items: buffer entries, oldest first, spaced ``sample_interval`` apart.
    :param sample_interval: [s] spacing; None means the core's step.
    :param num_steps: entries wanted (the present included).
    :return: at most ``num_steps`` entries ending at the present.
    """
    stride = 1 if sample_interval is None else iteration_stride(float(sample_interval), "history buffer")
    return list(items)[::-1][::stride][:num_steps][::-1]


def route_in_region(route_roadblock_ids: Sequence[str], region: MapRegion) -> Tuple[str, ...]:
    """:param route_roadblock_ids: route (map object ids). :param region: a converted map region.
    :return: the route's roadblocks the region holds, in route order. Every route roadblock is in
        the region except bridge connectors merged back into their lanes, which the core map lacks."""
    return tuple(r for r in route_roadblock_ids if r in region.road_map.roadblocks)


def region_around_present(
    map_cache: RoadMapCache, map_api: AbstractMap, ego_states: Sequence[EgoState], route_roadblock_ids: Sequence[str]
) -> MapRegion:
    """:param map_cache: region cache. :param map_api: the map. :param ego_states: ego history,
    last = present. :param route_roadblock_ids: route. :return: the cached region around ego's
    present rear axle."""
    present = ego_states[-1].rear_axle
    return map_cache.region(map_api, np.array([present.x, present.y]), tuple(str(r) for r in route_roadblock_ids))


def scene_time_s(current_input: PlannerInput, time_base: TimeBase) -> float:
    """:param current_input: the iteration's planner input. :param time_base: ``"iteration"``:
    ``index * DT``, the core simulator's clock (one iteration per 0.1 s step); ``"sample_interval"``:
    ``index * history.sample_interval`` (``DT`` when the buffer has none), the clock of the
    scenario's own iterations. :return: [s] the scene's time since iteration 0."""
    index = int(current_input.iteration.index)
    if time_base == "iteration":
        return float(current_input.iteration.index * DT)
    if time_base == "sample_interval":
        interval = current_input.history.sample_interval
        return index * (DT if interval is None else float(interval))
    raise ValueError(f"time_base must be one of {TIME_BASES}, got {time_base!r}")


def scene_from_planner_input(
    current_input: PlannerInput,
    initialization: PlannerInitialization,
    scenario_id: str,
    *,
    num_history: Optional[int] = None,
    time_base: TimeBase = "iteration",
    region: Optional[MapRegion] = None,
    map_cache: Optional[RoadMapCache] = None,
    filter_route: bool = False,
    frame_cache: Optional[FrameCache] = None,
    history_error: Type[ValueError] = ConversionError,
) -> Scene:
    """The core scene of one nuPlan simulation step.

    :param current_input: the iteration's planner input (history buffer, lights).
    :param initialization: route, goal and map.
    :param scenario_id: id recorded in the scene.
    :param num_history: None: the whole history buffer as nuPlan holds it, never trimmed or
        resampled; n: its last ``n + 1`` entries stepped to 0.1 s by the buffer's sample interval
        (see :func:`history_window`).
    :param time_base: how ``time_s`` follows from the iteration index (see :func:`scene_time_s`).
    :param region: the map region to use as it is (a caller that holds a region across steps and
        initialises its planner on it); exactly one of ``region`` and ``map_cache``.
    :param map_cache: a region cache asked for the region around ego's present pose on this call.
    :param filter_route: keep only the route roadblocks the region holds (see
        :func:`route_in_region`); False keeps ``initialization.route_roadblock_ids`` as given.
    :param frame_cache: converted observation frames to reuse across calls.
    :param history_error: the exception type raised when the (windowed) history's ego states and
        observations differ in number, checked before the map region is queried: the adapter's
        ConversionError (answered by an emergency brake) or the feature builder's own error.
    :return: the scene.
    :raises history_error: see above.
    """
    if (region is None) == (map_cache is None):
        raise ValueError("scene_from_planner_input needs exactly one of region and map_cache")
    buffer = current_input.history
    if num_history is None:
        egos: Sequence[EgoState] = buffer.ego_states
        observations = list(buffer.observations)
    else:
        egos = history_window(buffer.ego_states, buffer.sample_interval, num_history + 1)
        observations = history_window(buffer.observations, buffer.sample_interval, num_history + 1)
    check_history_lengths(egos, observations, history_error)
    time_s = scene_time_s(current_input, time_base)
    if region is None:
        assert map_cache is not None
        region = region_around_present(map_cache, initialization.map_api, egos, initialization.route_roadblock_ids)
    route: Sequence[str] = initialization.route_roadblock_ids
    if filter_route:
        route = route_in_region(tuple(route), region)
    return scene_from_nuplan(
        egos,
        observations,
        current_input.traffic_light_data or [],
        route,
        initialization.mission_goal,
        region.road_map,
        scenario_id,
        int(current_input.iteration.index),
        time_s,
        frame_cache,
    )


__all__ = [
    "TIME_BASES",
    "TimeBase",
    "history_window",
    "region_around_present",
    "route_in_region",
    "scene_from_planner_input",
    "scene_time_s",
]
