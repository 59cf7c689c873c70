"""An ``AbstractScenario`` over a synthetic :class:`ScenarioLog`, so nuPlan's simulator runs it.

Log index ``k = num_history + iteration``; the database interval is the log's 0.1 s (nuPlan's
logs are 20 Hz with scenarios sampled at 0.1 s; a 10 Hz log needs no resampling). 150 iterations.
The map is served by an :class:`InMemoryMapsDB`; route and traffic-light ids are its fids.
"""

from __future__ import annotations

from typing import Generator, List, Optional, Set, Tuple

import numpy as np
from nuplan.common.actor_state.ego_state import EgoState
from nuplan.common.actor_state.state_representation import StateSE2, TimePoint
from nuplan.common.actor_state.tracked_objects import TrackedObjects
from nuplan.common.actor_state.vehicle_parameters import VehicleParameters, get_pacifica_parameters
from nuplan.common.maps.abstract_map import AbstractMap
from nuplan.common.maps.maps_datatypes import TrafficLightStatusData, TrafficLightStatuses
from nuplan.common.maps.nuplan_map.nuplan_map import NuPlanMap
from nuplan.planning.scenario_builder.abstract_scenario import AbstractScenario
from nuplan.planning.simulation.observation.observation_type import DetectionsTracks, Sensors
from nuplan.planning.simulation.trajectory.trajectory_sampling import TrajectorySampling

from betop_planner.nuplan.conversions import (
    ego_array_to_state,
    time_point_of_index,
    tracks_to_tracked_objects,
    traffic_lights_from_dict,
)
from betop_planner.nuplan.world.maps_db import InMemoryMapsDB, MapLayers, build_map_layers
from betop_planner.scene import ScenarioLog

LOG_NAME_PREFIX = "betop_synthetic"


class ScenarioAdapterError(ValueError):
    """A query outside the log (iteration, horizon) or an unsupported request."""


def scenario_token(scenario_id: str) -> str:
    """:param scenario_id: core id such as ``"cut_in/0042"``. :return: a path-safe token (``"cut_in-0042"``)."""
    return scenario_id.replace("/", "-")


class SyntheticScenario(AbstractScenario):
    """A synthetic log seen through nuPlan's scenario interface.

    :param log: the core log.
    :param maps_db: maps DB to serve the map from (the log's map is registered in it).
    :param reference: (scenario_type, seed) the log was generated from; lets the scenario be
        pickled by reference (worker pools) instead of by value.
    """

    def __init__(self, log: ScenarioLog, maps_db: Optional[InMemoryMapsDB] = None, reference: Optional[Tuple[str, int]] = None) -> None:
        self._log = log
        self._reference = reference
        self._maps_db = maps_db if maps_db is not None else InMemoryMapsDB()
        self._layers: MapLayers = build_map_layers(log.map)
        self._maps_db.register(self._layers)
        self._route = self._layers.expand_route(log.route_roadblock_ids)
        self._map_api: Optional[NuPlanMap] = None

    @classmethod
    def from_reference(cls, scenario_type: str, seed: int) -> "SyntheticScenario":
        """:param scenario_type: synthetic scenario type. :param seed: seed. :return: the generated scenario."""
        from betop_planner.scenarios import generate

        return cls(generate(scenario_type, int(seed)), reference=(scenario_type, int(seed)))

    def __reduce__(self):  # type: ignore[no-untyped-def]
        """Pickle by (type, seed) where known: a log holds shapely trees that are costly to ship."""
        if self._reference is not None:
            return SyntheticScenario.from_reference, self._reference
        return SyntheticScenario, (self._log, None, None)

    # ------------------------------------------------------------------ helpers
    @property
    def log(self) -> ScenarioLog:
        """:return: the core log."""
        return self._log

    @property
    def map_layers(self) -> MapLayers:
        """:return: the map's layers and id tables."""
        return self._layers

    def _index(self, iteration: int) -> int:
        if not 0 <= iteration < self._log.num_iterations:
            raise ScenarioAdapterError(f"scenario '{self.token}': iteration {iteration} outside [0, {self._log.num_iterations})")
        return self._log.num_history + int(iteration)

    def _sample(self, iteration: int, time_horizon: float, num_samples: Optional[int], past: bool) -> List[int]:
        """Log indices strictly before (past) or after (future) an iteration, oldest first, clipped to the log."""
        if time_horizon <= 0:
            raise ScenarioAdapterError(f"time_horizon must be positive, got {time_horizon}")
        k = self._index(iteration)
        steps = int(round(time_horizon / self._log.dt))
        n = steps if num_samples is None else int(num_samples)
        stride = max(1, int(round(steps / max(n, 1))))
        if past:
            idx = [k - stride * j for j in range(n, 0, -1)]
            return [i for i in idx if i >= 0]
        idx = [k + stride * j for j in range(1, n + 1)]
        return [i for i in idx if i < self._log.num_steps]

    def _ego(self, k: int) -> EgoState:
        """:param k: log index. :return: the expert's state there, yaw rate from its steering and yaw
        acceleration from the row before (as nuPlan's bicycle model would have propagated it)."""
        previous = self._log.ego[k - 1] if k > 0 else None
        return ego_array_to_state(self._log.ego[k], time_point_of_index(k), self.ego_vehicle_parameters, previous, self._log.dt)

    def _objects(self, k: int) -> DetectionsTracks:
        return DetectionsTracks(tracks_to_tracked_objects(self._log.agents, k, time_point_of_index(k)))

    def _lights(self, k: int) -> List[TrafficLightStatusData]:
        return traffic_lights_from_dict(self._log.traffic_lights.at(k), self._layers.fid_of, time_point_of_index(k))

    # ------------------------------------------------------------------ AbstractScenario
    @property
    def token(self) -> str:
        """Inherited, see superclass."""
        return scenario_token(self._log.scenario_id)

    @property
    def log_name(self) -> str:
        """Inherited, see superclass."""
        return f"{LOG_NAME_PREFIX}_{self._log.scenario_type}"

    @property
    def scenario_name(self) -> str:
        """Inherited, see superclass."""
        return self.token

    @property
    def ego_vehicle_parameters(self) -> VehicleParameters:
        """Inherited, see superclass."""
        return get_pacifica_parameters()

    @property
    def scenario_type(self) -> str:
        """Inherited, see superclass."""
        return self._log.scenario_type

    @property
    def map_api(self) -> AbstractMap:
        """Inherited, see superclass."""
        if self._map_api is None:
            self._map_api = NuPlanMap(self._maps_db, self._layers.map_name)
        return self._map_api

    @property
    def database_interval(self) -> float:
        """Inherited, see superclass."""
        return float(self._log.dt)

    def get_number_of_iterations(self) -> int:
        """Inherited, see superclass."""
        return int(self._log.num_iterations)

    def get_time_point(self, iteration: int) -> TimePoint:
        """Inherited, see superclass."""
        return time_point_of_index(self._index(iteration))

    def get_lidar_to_ego_transform(self) -> np.ndarray:
        """Inherited, see superclass: there is no lidar; identity."""
        return np.eye(4)

    def get_mission_goal(self) -> Optional[StateSE2]:
        """Inherited, see superclass."""
        g = self._log.mission_goal
        return StateSE2(g[0], g[1], g[2])

    def get_route_roadblock_ids(self) -> List[str]:
        """Inherited, see superclass: fids, bridge connectors included."""
        return list(self._route)

    def get_expert_goal_state(self) -> StateSE2:
        """Inherited, see superclass."""
        return self.get_ego_state_at_iteration(self.get_number_of_iterations() - 1).rear_axle

    def get_tracked_objects_at_iteration(self, iteration: int, future_trajectory_sampling: Optional[TrajectorySampling] = None) -> DetectionsTracks:
        """Inherited, see superclass. Agent predictions (future_trajectory_sampling) are not attached."""
        return self._objects(self._index(iteration))

    def get_tracked_objects_within_time_window_at_iteration(
        self,
        iteration: int,
        past_time_horizon: float,
        future_time_horizon: float,
        filter_track_tokens: Optional[Set[str]] = None,
        future_trajectory_sampling: Optional[TrajectorySampling] = None,
    ) -> DetectionsTracks:
        """Inherited, see superclass."""
        k = self._index(iteration)
        lo = max(0, k - int(round(past_time_horizon / self._log.dt)))
        hi = min(self._log.num_steps - 1, k + int(round(future_time_horizon / self._log.dt)))
        objects = []
        for j in range(lo, hi + 1):
            for obj in self._objects(j).tracked_objects.tracked_objects:
                if filter_track_tokens is None or obj.track_token in filter_track_tokens:
                    objects.append(obj)
        objects.sort(key=lambda o: (o.tracked_object_type.value, o.metadata.timestamp_us, o.track_token))
        return DetectionsTracks(TrackedObjects(objects))

    def get_sensors_at_iteration(self, iteration: int, channels: Optional[list] = None) -> Sensors:
        """Inherited, see superclass: synthetic logs have no sensors."""
        self._index(iteration)
        return Sensors(pointcloud=None, images=None)

    def get_ego_state_at_iteration(self, iteration: int) -> EgoState:
        """Inherited, see superclass."""
        return self._ego(self._index(iteration))

    def get_traffic_light_status_at_iteration(self, iteration: int) -> Generator[TrafficLightStatusData, None, None]:
        """Inherited, see superclass."""
        yield from self._lights(self._index(iteration))

    def get_past_traffic_light_status_history(
        self, iteration: int, time_horizon: float, num_samples: Optional[int] = None
    ) -> Generator[TrafficLightStatuses, None, None]:
        """Inherited, see superclass."""
        for k in self._sample(iteration, time_horizon, num_samples, past=True):
            yield TrafficLightStatuses(self._lights(k))

    def get_future_traffic_light_status_history(
        self, iteration: int, time_horizon: float, num_samples: Optional[int] = None
    ) -> Generator[TrafficLightStatuses, None, None]:
        """Inherited, see superclass."""
        for k in self._sample(iteration, time_horizon, num_samples, past=False):
            yield TrafficLightStatuses(self._lights(k))

    def get_future_timestamps(self, iteration: int, time_horizon: float, num_samples: Optional[int] = None) -> Generator[TimePoint, None, None]:
        """Inherited, see superclass."""
        for k in self._sample(iteration, time_horizon, num_samples, past=False):
            yield time_point_of_index(k)

    def get_past_timestamps(self, iteration: int, time_horizon: float, num_samples: Optional[int] = None) -> Generator[TimePoint, None, None]:
        """Inherited, see superclass."""
        for k in self._sample(iteration, time_horizon, num_samples, past=True):
            yield time_point_of_index(k)

    def get_ego_future_trajectory(self, iteration: int, time_horizon: float, num_samples: Optional[int] = None) -> Generator[EgoState, None, None]:
        """Inherited, see superclass."""
        for k in self._sample(iteration, time_horizon, num_samples, past=False):
            yield self._ego(k)

    def get_ego_past_trajectory(self, iteration: int, time_horizon: float, num_samples: Optional[int] = None) -> Generator[EgoState, None, None]:
        """Inherited, see superclass."""
        for k in self._sample(iteration, time_horizon, num_samples, past=True):
            yield self._ego(k)

    def get_past_sensors(
        self, iteration: int, time_horizon: float, num_samples: Optional[int] = None, channels: Optional[list] = None
    ) -> Generator[Sensors, None, None]:
        """Inherited, see superclass: synthetic logs have no sensors."""
        for _ in self._sample(iteration, time_horizon, num_samples, past=True):
            yield Sensors(pointcloud=None, images=None)

    def get_past_tracked_objects(
        self,
        iteration: int,
        time_horizon: float,
        num_samples: Optional[int] = None,
        future_trajectory_sampling: Optional[TrajectorySampling] = None,
    ) -> Generator[DetectionsTracks, None, None]:
        """Inherited, see superclass."""
        for k in self._sample(iteration, time_horizon, num_samples, past=True):
            yield self._objects(k)

    def get_future_tracked_objects(
        self,
        iteration: int,
        time_horizon: float,
        num_samples: Optional[int] = None,
        future_trajectory_sampling: Optional[TrajectorySampling] = None,
    ) -> Generator[DetectionsTracks, None, None]:
        """Inherited, see superclass."""
        for k in self._sample(iteration, time_horizon, num_samples, past=False):
            yield self._objects(k)
