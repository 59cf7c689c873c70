"""The core feature builder behind the devkit's training API (``AbstractFeatureBuilder`` / ``AbstractTargetBuilder``).

Both builders turn nuPlan objects into a core :class:`Scene` (ego history, tracked objects keyed
by track token, traffic lights, route, the map region around ego from a :class:`RoadMapCache`)
and then call the core :func:`build_features` / :func:`build_targets`, so a model trained through
nuPlan's ``run_training`` sees exactly the arrays the core's cache holds for the same scene.
The feature objects wrap the core's dict of arrays (keys of :mod:`betop_planner.features.spec`).
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any, ClassVar, Dict, List, Optional, Tuple, Type

import numpy as np
import torch
from nuplan.planning.scenario_builder.abstract_scenario import AbstractScenario
from nuplan.planning.simulation.planner.abstract_planner import PlannerInitialization, PlannerInput
from nuplan.planning.training.preprocessing.feature_builders.abstract_feature_builder import AbstractFeatureBuilder
from nuplan.planning.training.preprocessing.features.abstract_model_feature import (
    AbstractModelFeature,
    FeatureDataType,
    to_tensor,
)
from nuplan.planning.training.preprocessing.target_builders.abstract_target_builder import AbstractTargetBuilder

from betop_planner.common.state import DT
from betop_planner.features.builder import build_features, build_targets
from betop_planner.features.spec import FeatureSpec
from betop_planner.nuplan.conversions import (
    check_history_lengths,
    ego_states_to_array,
    observations_to_tracks,
    scene_from_nuplan,
)
from betop_planner.nuplan.plugin.map_api import DEFAULT_RADIUS, RoadMapCache
from betop_planner.nuplan.plugin.planner_input import history_window, region_around_present, scene_from_planner_input
from betop_planner.scene import Scene

#: model inputs (plus the frame's world pose), as :func:`build_features` returns them
FEATURE_KEYS: Tuple[str, ...] = (
    "agent_history",
    "agent_history_mask",
    "agent_type",
    "agent_mask",
    "map_points",
    "map_points_mask",
    "map_mask",
    "map_type",
    "map_on_route",
    "map_traffic_light",
    "map_speed_limit",
    "map_has_speed_limit",
    "ego_pose",
)
#: training targets and BeTop labels, as :func:`build_targets` returns them
TARGET_KEYS: Tuple[str, ...] = ("agent_future", "agent_future_mask", "topo_agent", "topo_map")
#: a key whose rank tells an unbatched sample ([A]) from a batch ([B, A])
_RANK_KEY = {"features": ("agent_mask", 1), "targets": ("agent_future_mask", 2)}


class FeatureBuildError(ValueError):
    """nuPlan inputs cannot become a core scene or feature (the message names the field)."""


# ---------------------------------------------------------------------------------------------
# Feature containers
# ---------------------------------------------------------------------------------------------


@dataclass
class _ArrayDictFeature(AbstractModelFeature):
    """A dict of arrays / tensors with fixed keys; a batch adds a leading axis to every value.

    :param data: key -> numpy array or torch tensor.
    """

    data: Dict[str, FeatureDataType]
    REQUIRED_KEYS: ClassVar[Tuple[str, ...]] = ()
    _KIND: ClassVar[str] = "features"

    def __post_init__(self) -> None:
        missing = [k for k in self.REQUIRED_KEYS if k not in self.data]
        if missing:
            raise FeatureBuildError(f"{type(self).__name__} lacks the keys {missing}")

    @property
    def is_batched(self) -> bool:
        """:return: True when the values carry a leading batch axis."""
        key, rank = _RANK_KEY[self._KIND]
        return len(self.data[key].shape) == rank + 1

    def to_feature_tensor(self) -> "_ArrayDictFeature":
        """Inherited, see superclass."""
        return type(self)({k: to_tensor(v) for k, v in self.data.items()})

    def to_device(self, device: torch.device) -> "_ArrayDictFeature":
        """Inherited, see superclass."""
        return type(self)({k: to_tensor(v).to(device=device) for k, v in self.data.items()})

    def serialize(self) -> Dict[str, Any]:
        """Inherited, see superclass: the flat key -> array dict (what ``default_collate`` batches)."""
        return dict(self.data)

    @classmethod
    def deserialize(cls, data: Dict[str, Any]) -> "_ArrayDictFeature":
        """Inherited, see superclass."""
        return cls(dict(data))

    def unpack(self) -> List["_ArrayDictFeature"]:
        """Inherited, see superclass: one feature per batch element (an unbatched feature is its own list)."""
        if not self.is_batched:
            return [self]
        size = len(next(iter(self.data.values())))
        return [type(self)({k: v[i] for k, v in self.data.items()}) for i in range(size)]

    def numpy(self) -> Dict[str, np.ndarray]:
        """:return: the values as numpy arrays (tensors are moved to the CPU)."""
        return {k: v.detach().cpu().numpy() if isinstance(v, torch.Tensor) else np.asarray(v) for k, v in self.data.items()}


@dataclass
class BetopFeatures(_ArrayDictFeature):
    """BeTopNet's inputs (the keys of :data:`FEATURE_KEYS`). :param data: key -> array."""

    REQUIRED_KEYS: ClassVar[Tuple[str, ...]] = FEATURE_KEYS
    _KIND: ClassVar[str] = "features"


@dataclass
class BetopTargets(_ArrayDictFeature):
    """BeTopNet's targets and topology labels (the keys of :data:`TARGET_KEYS`). :param data: key -> array."""

    REQUIRED_KEYS: ClassVar[Tuple[str, ...]] = TARGET_KEYS
    _KIND: ClassVar[str] = "targets"


# ---------------------------------------------------------------------------------------------
# nuPlan -> core scene
# ---------------------------------------------------------------------------------------------


def scene_from_scenario(scenario: AbstractScenario, iteration: int, map_cache: RoadMapCache, num_history: int) -> Scene:
    """The scene at a scenario iteration with the logged past (``num_history`` steps of 0.1 s).

    :param scenario: nuPlan scenario.
    :param iteration: scenario iteration.
    :param map_cache: region cache.
    :param num_history: past steps before the present.
    :return: the scene.
    """
    horizon = num_history * DT
    egos = list(scenario.get_ego_past_trajectory(iteration, horizon, num_history)) if num_history else []
    objs = list(scenario.get_past_tracked_objects(iteration, horizon, num_history)) if num_history else []
    egos.append(scenario.get_ego_state_at_iteration(iteration))
    objs.append(scenario.get_tracked_objects_at_iteration(iteration))
    check_history_lengths(egos, objs, FeatureBuildError)
    route = scenario.get_route_roadblock_ids()
    region = region_around_present(map_cache, scenario.map_api, egos, route)
    return scene_from_nuplan(
        egos,
        objs,
        list(scenario.get_traffic_light_status_at_iteration(iteration)),
        route,
        scenario.get_mission_goal(),
        region.road_map,
        str(scenario.token),
        iteration,
        iteration * float(scenario.database_interval),
    )


def scene_from_simulation(current_input: PlannerInput, initialization: PlannerInitialization, map_cache: RoadMapCache, num_history: int) -> Scene:
    """The scene a learned planner's features are built on in nuPlan's simulation: the same
    window, clock and map region as a scenario iteration's (see :func:`scene_from_scenario`).

    :param current_input: the iteration's planner input (history buffer, lights).
    :param initialization: route, goal and map.
    :param map_cache: region cache.
    :param num_history: past steps before the present.
    :return: the scene.
    :raises FeatureBuildError: the history's ego states and observations differ in number.
    """
    return scene_from_planner_input(
        current_input,
        initialization,
        "simulation",
        num_history=num_history,
        time_base="sample_interval",
        map_cache=map_cache,
        filter_route=False,
        history_error=FeatureBuildError,
    )


# ---------------------------------------------------------------------------------------------
# Builders
# ---------------------------------------------------------------------------------------------


@dataclass
class _SceneSource:
    """Spec and map cache shared by the feature and target builders (cache dropped when pickled).

    :param spec: feature sizes.
    :param map_radius: [m] radius of the converted map region (must exceed ``spec.map_radius``).
    """

    spec: FeatureSpec = FeatureSpec()
    map_radius: float = DEFAULT_RADIUS
    _cache: Optional[RoadMapCache] = field(default=None, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if isinstance(self.spec, dict):  # Hydra hands dataclass fields over as dicts
            self.spec = FeatureSpec(**self.spec)
        if not self.map_radius > max(self.spec.map_radius, self.spec.agent_radius):
            raise FeatureBuildError(
                f"map_radius ({self.map_radius} m) must exceed the feature radii (map {self.spec.map_radius} m, agents {self.spec.agent_radius} m)"
            )

    @property
    def map_cache(self) -> RoadMapCache:
        """:return: the region cache (made on first use)."""
        if self._cache is None:
            self._cache = RoadMapCache(radius=self.map_radius)
        return self._cache

    def __getstate__(self) -> Dict[str, Any]:
        """Worker pools pickle builders: converted regions (shapely trees) stay behind."""
        state = {f.name: getattr(self, f.name) for f in fields(self)}
        state["_cache"] = None
        return state

    def __setstate__(self, state: Dict[str, Any]) -> None:
        """:param state: from :meth:`__getstate__`."""
        for k, v in state.items():
            object.__setattr__(self, k, v)


@dataclass
class BetopFeatureBuilder(_SceneSource, AbstractFeatureBuilder):
    """Core features from nuPlan scenarios (training) or planner inputs (simulation).

    :param spec: feature sizes.
    :param map_radius: [m] radius of the converted map region.
    """

    @classmethod
    def get_feature_type(cls) -> Type[AbstractModelFeature]:
        """Inherited, see superclass."""
        return BetopFeatures  # type: ignore[return-value]

    @classmethod
    def get_feature_unique_name(cls) -> str:
        """Inherited, see superclass."""
        return "betop_features"

    def scene_from_scenario(self, scenario: AbstractScenario, iteration: int = 0) -> Scene:
        """:param scenario: nuPlan scenario. :param iteration: its iteration. :return: the core scene."""
        return scene_from_scenario(scenario, iteration, self.map_cache, self.spec.num_history - 1)

    def get_features_from_scenario(self, scenario: AbstractScenario) -> BetopFeatures:
        """Inherited, see superclass: features at iteration 0 with the logged past."""
        return BetopFeatures(build_features(self.scene_from_scenario(scenario, 0), self.spec))

    def get_features_from_simulation(self, current_input: PlannerInput, initialization: PlannerInitialization) -> BetopFeatures:
        """Inherited, see superclass."""
        scene = scene_from_simulation(current_input, initialization, self.map_cache, self.spec.num_history - 1)
        return BetopFeatures(build_features(scene, self.spec))


@dataclass
class BetopTargetBuilder(_SceneSource, AbstractTargetBuilder):
    """Ego / agent futures and the BeTop topology labels of a scenario's iteration 0.

    The labels depend on the features (selected agents, map polylines), so the builder builds
    them too, with the same spec and map radius as :class:`BetopFeatureBuilder` should use.

    :param spec: feature sizes.
    :param map_radius: [m] radius of the converted map region.
    """

    @classmethod
    def get_feature_type(cls) -> Type[AbstractModelFeature]:
        """Inherited, see superclass."""
        return BetopTargets  # type: ignore[return-value]

    @classmethod
    def get_feature_unique_name(cls) -> str:
        """Inherited, see superclass."""
        return "betop_targets"

    def get_targets(self, scenario: AbstractScenario) -> BetopTargets:
        """Inherited, see superclass."""
        scene = scene_from_scenario(scenario, 0, self.map_cache, self.spec.num_history - 1)
        features = build_features(scene, self.spec)
        horizon = self.spec.num_future * DT
        future_ego = ego_states_to_array(list(scenario.get_ego_future_trajectory(0, horizon, self.spec.num_future)))
        future_agents = observations_to_tracks(list(scenario.get_future_tracked_objects(0, horizon, self.spec.num_future)))
        return BetopTargets(build_targets(scene, future_ego, future_agents, features, self.spec))


__all__ = [
    "BetopFeatureBuilder",
    "BetopFeatures",
    "BetopTargetBuilder",
    "BetopTargets",
    "FEATURE_KEYS",
    "FeatureBuildError",
    "TARGET_KEYS",
    "history_window",  # re-exported from planner_input for callers that import it from here
    "scene_from_scenario",
    "scene_from_simulation",
]
