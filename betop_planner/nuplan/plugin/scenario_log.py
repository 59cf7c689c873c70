"""nuPlan ``AbstractScenario`` -> core :class:`ScenarioLog`, so nuPlan data feeds the core's cache and tools.

The log holds, at the core's 0.1 s step: ``num_history`` steps before iteration 0, every scenario
iteration and ``num_future`` steps after the last one. A scenario sampled faster than 0.1 s (nuPlan's
20 Hz logs with ``subsample_ratio: 1``) keeps every ``round(0.1 / database_interval)``-th iteration.

Ids are nuPlan's: tracks by track token, traffic lights by lane connector id, route and map by
map object id. The map is the region of the scenario's map around the whole ego path (plus a
margin), converted once with :func:`betop_planner.nuplan.plugin.map_api.build_road_map`, or, given a
:class:`~betop_planner.nuplan.plugin.map_api.RoadMapCache`, the cache's fixed-radius region around ego's
first iteration (PDMScore scores thousands of one-iteration logs on a few maps).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
from nuplan.common.actor_state.state_representation import StateSE2
from nuplan.common.maps.abstract_map import AbstractMap
from nuplan.common.maps.maps_datatypes import SemanticMapLayer
from nuplan.planning.scenario_builder.abstract_scenario import AbstractScenario

from betop_planner.common.state import DT, NUM_FUTURE_STEPS, NUM_HISTORY_STEPS, TrafficLightStatus
from betop_planner.features.spec import FeatureSpec
from betop_planner.maps.map_model import RoadMap
from betop_planner.nuplan.conversions import ego_states_to_array, observations_to_tracks, traffic_lights_to_dict
from betop_planner.nuplan.plugin.map_api import MapRegion, RoadMapCache, build_road_map
from betop_planner.scene import ScenarioLog, TrafficLights

#: [m] map kept beyond the ego path: the feature radius plus one polyline piece
DEFAULT_MAP_MARGIN = FeatureSpec().map_radius + FeatureSpec().polyline_length
#: semantic layers the map conversion reads (directly or through the devkit's map objects)
REQUIRED_MAP_LAYERS: Tuple[SemanticMapLayer, ...] = (
    SemanticMapLayer.LANE,
    SemanticMapLayer.LANE_CONNECTOR,
    SemanticMapLayer.ROADBLOCK,
    SemanticMapLayer.ROADBLOCK_CONNECTOR,
    SemanticMapLayer.BASELINE_PATHS,
    SemanticMapLayer.BOUNDARIES,
    SemanticMapLayer.STOP_LINE,
    SemanticMapLayer.CROSSWALK,
    SemanticMapLayer.INTERSECTION,
)
_ROUTE_LAYERS = (SemanticMapLayer.ROADBLOCK, SemanticMapLayer.ROADBLOCK_CONNECTOR)
_INTERVAL_TOLERANCE = 1e-6  # [s] database intervals are decimal fractions of a second


class ScenarioLogConversionError(ValueError):
    """A nuPlan scenario cannot become a core log; the message names the scenario token."""


class MissingMapLayerError(ScenarioLogConversionError):
    """The scenario's map cannot serve a layer the conversion needs (the message names it)."""


class UnknownRouteRoadblockError(ScenarioLogConversionError):
    """The scenario's route names a roadblock that is on neither roadblock layer of its map."""


@dataclass(frozen=True)
class ScenarioLogConfig:
    """How much of a scenario the log holds.

    :param num_history: steps of 0.1 s before iteration 0.
    :param num_future: steps of 0.1 s after the last iteration.
    :param map_margin: [m] map kept around the ego path.
    :param max_iterations: keep at most this many (0.1 s) iterations; None keeps all.
    """

    num_history: int = NUM_HISTORY_STEPS
    num_future: int = NUM_FUTURE_STEPS
    map_margin: float = DEFAULT_MAP_MARGIN
    max_iterations: Optional[int] = None

    def __post_init__(self) -> None:
        if self.num_history < 0 or self.num_future < 0:
            raise ValueError(f"ScenarioLogConfig: num_history and num_future must be >= 0, got {self.num_history}, {self.num_future}")
        if not self.map_margin > 0:
            raise ValueError(f"ScenarioLogConfig.map_margin must be positive, got {self.map_margin}")
        if self.max_iterations is not None and self.max_iterations < 1:
            raise ValueError(f"ScenarioLogConfig.max_iterations must be >= 1 or None, got {self.max_iterations}")


def iteration_stride(database_interval: float, token: str = "<scenario>") -> int:
    """:param database_interval: [s] spacing of a scenario's iterations. :param token: for errors.
    :return: how many iterations make one 0.1 s step."""
    if not database_interval > 0:
        raise ScenarioLogConversionError(f"scenario '{token}': database_interval must be positive, got {database_interval}")
    stride = int(round(DT / database_interval))
    if stride < 1 or abs(stride * database_interval - DT) > _INTERVAL_TOLERANCE:
        raise ScenarioLogConversionError(f"scenario '{token}': database_interval {database_interval} s does not divide the core's {DT} s step")
    return stride


def check_map_layers(map_api: AbstractMap, token: str) -> None:
    """Load every layer the map conversion reads, so a missing one fails here, by name.

    Only maps exposing the devkit ``NuPlanMap``'s layer accessor can be checked up front; others
    fail (wrapped, with the token) when the region is converted.

    :param map_api: the scenario's map.
    :param token: scenario token, for the message.
    """
    getter = getattr(map_api, "_get_vector_map_layer", None)
    if getter is None:
        return
    for layer in REQUIRED_MAP_LAYERS:
        try:
            getter(layer)
        except Exception as exc:  # noqa: BLE001 - the maps DB decides what a missing layer raises
            raise MissingMapLayerError(
                f"scenario '{token}': map '{map_api.map_name}' cannot serve layer {layer.name}: {type(exc).__name__}: {exc}"
            ) from exc


def check_route(map_api: AbstractMap, route_roadblock_ids: Sequence[str], token: str) -> None:
    """:param map_api: the scenario's map. :param route_roadblock_ids: its route. :param token: for the message.
    Raises :class:`UnknownRouteRoadblockError` for an empty route or a roadblock on neither roadblock layer."""
    if not route_roadblock_ids:
        raise UnknownRouteRoadblockError(f"scenario '{token}': the route is empty")
    for rb_id in route_roadblock_ids:
        found = None
        for layer in _ROUTE_LAYERS:
            try:
                found = map_api.get_map_object(str(rb_id), layer)
            except (ValueError, KeyError):  # ids the map cannot even parse are unknown too
                found = None
            if found is not None:
                break
        if found is None:
            raise UnknownRouteRoadblockError(
                f"scenario '{token}': route roadblock '{rb_id}' is on neither ROADBLOCK nor ROADBLOCK_CONNECTOR of map '{map_api.map_name}'"
            )


def map_region_of_path(path_xy: np.ndarray, margin: float) -> Tuple[np.ndarray, float]:
    """The smallest circle around a path's bounding box centre holding the whole path, grown by a margin.

    :param path_xy: [T, 2] positions.
    :param margin: [m] extra radius.
    :return: ([2] centre, radius).
    """
    lo, hi = path_xy.min(axis=0), path_xy.max(axis=0)
    centre = (lo + hi) / 2.0
    reach = float(np.linalg.norm(path_xy - centre, axis=-1).max())
    return centre, reach + float(margin)


def _lights_over_time(per_step: Sequence[Dict[str, TrafficLightStatus]]) -> TrafficLights:
    """:param per_step: lane connector id -> status, one dict per step. :return: [T, K] lights, UNKNOWN where unreported."""
    lane_ids: List[str] = []
    seen = set()
    for step in per_step:
        for lid in step:
            if lid not in seen:
                seen.add(lid)
                lane_ids.append(lid)
    column = {lid: j for j, lid in enumerate(lane_ids)}
    status = np.full((len(per_step), len(lane_ids)), int(TrafficLightStatus.UNKNOWN), dtype=np.int64)  # [T, K]
    for t, step in enumerate(per_step):
        for lid, s in step.items():
            status[t, column[lid]] = int(s)
    return TrafficLights(tuple(lane_ids), status)


def _goal(scenario: AbstractScenario) -> np.ndarray:
    """:return: [3] the mission goal, or the expert's final pose where the scenario has none."""
    goal: Optional[StateSE2] = scenario.get_mission_goal()
    if goal is None:
        goal = scenario.get_expert_goal_state()
    return np.array([goal.x, goal.y, goal.heading], dtype=np.float64)


def scenario_to_log(scenario: AbstractScenario, config: ScenarioLogConfig = ScenarioLogConfig(), maps: Optional[RoadMapCache] = None) -> ScenarioLog:
    """Convert a nuPlan scenario into a core log (scenario id = the scenario's token).

    :param scenario: any nuPlan ``AbstractScenario``.
    :param config: history / future / map margin.
    :param maps: a region cache shared across scenarios of one map (PDMScore over many scenarios):
        the map is then the cache's fixed-radius region around ego's first iteration, reused by
        every scenario starting in the same cell; None converts the region around the whole ego
        path (``config.map_margin``) for this scenario alone.
    :return: the log.
    """
    token = str(scenario.token)
    stride = iteration_stride(float(scenario.database_interval), token)
    iterations = list(range(0, int(scenario.get_number_of_iterations()), stride))
    if config.max_iterations is not None:
        iterations = iterations[: config.max_iterations]
    if not iterations:
        raise ScenarioLogConversionError(f"scenario '{token}' has no iterations")
    first, last = iterations[0], iterations[-1]
    past_s, future_s = config.num_history * DT, config.num_future * DT

    egos = []
    observations = []
    lights: List[Dict[str, TrafficLightStatus]] = []
    if config.num_history:
        egos += list(scenario.get_ego_past_trajectory(first, past_s, config.num_history))
        observations += list(scenario.get_past_tracked_objects(first, past_s, config.num_history))
        past = scenario.get_past_traffic_light_status_history(first, past_s, config.num_history)
        lights += [traffic_lights_to_dict(s.traffic_lights) for s in past]
        counts = {"ego states": len(egos), "tracked objects": len(observations), "traffic light records": len(lights)}
        short = {k: v for k, v in counts.items() if v != config.num_history}
        if short:
            raise ScenarioLogConversionError(
                f"scenario '{token}': {config.num_history} history steps needed before iteration {first}, the scenario returned {short}"
            )
    egos += [scenario.get_ego_state_at_iteration(i) for i in iterations]
    observations += [scenario.get_tracked_objects_at_iteration(i) for i in iterations]
    lights += [traffic_lights_to_dict(scenario.get_traffic_light_status_at_iteration(i)) for i in iterations]
    if config.num_future:
        future_ego = list(scenario.get_ego_future_trajectory(last, future_s, config.num_future))
        future_obs = list(scenario.get_future_tracked_objects(last, future_s, config.num_future))
        future = scenario.get_future_traffic_light_status_history(last, future_s, config.num_future)
        future_lights = [traffic_lights_to_dict(s.traffic_lights) for s in future]
        # near the end of a log the future is cut short; keep what all three sources have
        n = min(len(future_ego), len(future_obs), len(future_lights))
        egos += future_ego[:n]
        observations += future_obs[:n]
        lights += future_lights[:n]

    ego = ego_states_to_array(egos)  # [T, EgoIndex.SIZE]
    tracks = observations_to_tracks(observations)
    route = tuple(str(r) for r in scenario.get_route_roadblock_ids())
    map_api = scenario.map_api
    check_map_layers(map_api, token)
    check_route(map_api, route, token)
    if maps is None:
        centre, radius = map_region_of_path(ego[:, :2], config.map_margin)
        road_map = convert_map_region(map_api, centre, radius, route, token)
    else:
        region = cached_map_region(maps, map_api, ego[config.num_history, :2], route, token)
        road_map, centre, radius = region.road_map, region.center, region.radius
    # every route roadblock is in the converted map, except the bridge connectors of synthetic maps
    # that the conversion merges back into their lanes (as the planner adapter drops them)
    route = tuple(r for r in route if r in road_map.roadblocks)
    return ScenarioLog(
        scenario_id=token,
        scenario_type=str(scenario.scenario_type),
        map=road_map,
        route_roadblock_ids=route,
        mission_goal=_goal(scenario),
        ego=ego,
        agents=tracks,
        traffic_lights=_lights_over_time(lights),
        num_history=config.num_history,
        num_iterations=len(iterations),
        dt=DT,
        metadata={
            "source": "nuplan",
            "token": token,
            "log_name": str(scenario.log_name),
            "map_name": str(map_api.map_name),
            "database_interval": float(scenario.database_interval),
            "iteration_stride": stride,
            "map_center": [float(centre[0]), float(centre[1])],
            "map_radius": float(radius),
        },
    )


def cached_map_region(maps: RoadMapCache, map_api: AbstractMap, centre: Sequence[float], route_roadblock_ids: Sequence[str], token: str) -> MapRegion:
    """:meth:`RoadMapCache.region` with its failures named after the scenario.

    :param maps: the region cache.
    :param map_api: the scenario's map.
    :param centre: (x, y) ego position at the first iteration.
    :param route_roadblock_ids: route (always included).
    :param token: scenario token, for the message.
    :return: the cached region.
    """
    try:
        return maps.region(map_api, centre, route_roadblock_ids)
    except Exception as exc:  # noqa: BLE001 - as in convert_map_region
        raise ScenarioLogConversionError(
            f"scenario '{token}': converting the {maps.radius:.0f} m region of map '{map_api.map_name}' around "
            f"{np.round(np.asarray(centre, dtype=float), 1).tolist()} failed: {type(exc).__name__}: {exc}"
        ) from exc


def convert_map_region(map_api: AbstractMap, centre: Sequence[float], radius: float, route_roadblock_ids: Sequence[str], token: str) -> RoadMap:
    """:func:`build_road_map` with its failures named after the scenario.

    :param map_api: the scenario's map.
    :param centre: (x, y) region centre.
    :param radius: [m] region radius.
    :param route_roadblock_ids: route (always included).
    :param token: scenario token, for the message.
    :return: the core map of the region.
    """
    try:
        return build_road_map(map_api, centre, radius, route_roadblock_ids)
    except Exception as exc:  # noqa: BLE001 - map objects raise many types; the token makes it actionable
        raise ScenarioLogConversionError(
            f"scenario '{token}': converting the region of map '{map_api.map_name}' "
            f"(centre {np.round(np.asarray(centre, dtype=float), 1).tolist()}, radius {radius:.0f} m) failed: "
            f"{type(exc).__name__}: {exc}"
        ) from exc


__all__ = [
    "DEFAULT_MAP_MARGIN",
    "MissingMapLayerError",
    "REQUIRED_MAP_LAYERS",
    "ScenarioLogConfig",
    "ScenarioLogConversionError",
    "UnknownRouteRoadblockError",
    "cached_map_region",
    "check_map_layers",
    "check_route",
    "convert_map_region",
    "iteration_stride",
    "map_region_of_path",
    "scenario_to_log",
]
