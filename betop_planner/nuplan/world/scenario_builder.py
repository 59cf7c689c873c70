"""An ``AbstractScenarioBuilder`` producing synthetic scenarios for the devkit's Hydra scripts.

The candidate set is a named suite or an explicit list (``"cut_in:0-1,stop_and_go:3"``); a
nuPlan ``ScenarioFilter`` then narrows it by scenario_types, scenario_tokens (``"cut_in-0000"`` or
``[log_name, token]``), log_names, map_names (core map names such as ``"intersection"``),
num_scenarios_per_type and limit_total_scenarios. The devkit's simulation builder only accepts
its own builder unless ``NUPLAN_SIMULATION_ALLOW_ANY_BUILDER=1`` is set (see docs/nuplan.md).
"""

from __future__ import annotations

from typing import Dict, List, Optional, Sequence, Tuple, Type

from nuplan.common.actor_state.vehicle_parameters import VehicleParameters
from nuplan.common.maps.abstract_map import AbstractMap
from nuplan.common.maps.abstract_map_factory import AbstractMapFactory
from nuplan.common.maps.nuplan_map.nuplan_map import NuPlanMap
from nuplan.planning.scenario_builder.abstract_scenario import AbstractScenario
from nuplan.planning.scenario_builder.abstract_scenario_builder import AbstractScenarioBuilder, RepartitionStrategy
from nuplan.planning.scenario_builder.scenario_filter import ScenarioFilter
from nuplan.planning.utils.multithreading.worker_pool import WorkerPool

from betop_planner.nuplan.world.maps_db import InMemoryMapsDB, MapsDBError, build_map_layers
from betop_planner.nuplan.world.scenario import SyntheticScenario, scenario_token
from betop_planner.scenarios import SCENARIO_TYPES, generate, parse_scenarios, suite

ScenarioRef = Tuple[str, int]


class ScenarioSelectionError(ValueError):
    """A filter names scenario types or tokens that the candidate set does not hold."""


class SyntheticMapFactory(AbstractMapFactory):
    """Opens maps of an in-memory maps DB, building them from the builder's scenarios on a miss.

    A map name is the core map's name plus a digest of its geometry, so it cannot be rebuilt from
    the name alone; tools that only instantiate the builder (nuBoard never calls ``get_scenarios``)
    get the map by generating the candidate scenarios until one has it.

    :param maps_db: the DB.
    :param candidates: (type, seed) pairs whose maps may be asked for.
    """

    def __init__(self, maps_db: InMemoryMapsDB, candidates: Sequence[ScenarioRef] = ()) -> None:
        self._maps_db = maps_db
        self._candidates = list(candidates)

    def build_map_from_name(self, map_name: str) -> AbstractMap:
        """Inherited, see superclass."""
        try:
            self._maps_db.map_layers(map_name)
        except MapsDBError:
            for ref in self._candidates:
                layers = build_map_layers(generate(*ref).map)
                self._maps_db.register(layers)
                if layers.map_name == map_name:
                    break
            else:
                raise MapsDBError(
                    f"map '{map_name}' is not the map of any of the builder's {len(self._candidates)} scenarios; "
                    "give the tool the scenario_builder.scenarios / suite the simulation ran"
                ) from None
        return NuPlanMap(self._maps_db, map_name)


def _token_of(ref: ScenarioRef) -> str:
    return scenario_token(f"{ref[0]}/{int(ref[1]):04d}")


def select_references(candidates: Sequence[ScenarioRef], scenario_filter: ScenarioFilter) -> List[ScenarioRef]:
    """Apply the parts of a ScenarioFilter that do not need the generated log.

    :param candidates: (type, seed) pairs in order.
    :param scenario_filter: nuPlan filter.
    :return: the selected pairs, in candidate order.
    """
    refs = list(candidates)
    types = scenario_filter.scenario_types
    if types:
        unknown = sorted(set(types) - set(SCENARIO_TYPES))
        if unknown:
            raise ScenarioSelectionError(f"unknown synthetic scenario types {unknown}; valid: {list(SCENARIO_TYPES)}")
        refs = [r for r in refs if r[0] in types]
    if scenario_filter.log_names:
        refs = [r for r in refs if f"betop_synthetic_{r[0]}" in scenario_filter.log_names]
    if scenario_filter.scenario_tokens:
        wanted = [t if isinstance(t, str) else str(list(t)[-1]) for t in scenario_filter.scenario_tokens]
        have = {_token_of(r): r for r in refs}
        missing = [t for t in wanted if t not in have]
        if missing:
            raise ScenarioSelectionError(f"scenario tokens {missing} are not in the candidate set (tokens look like 'cut_in-0000')")
        keep = set(wanted)
        refs = [r for r in refs if _token_of(r) in keep]
    if scenario_filter.num_scenarios_per_type is not None:
        per_type: Dict[str, int] = {}
        kept = []
        for r in refs:
            if per_type.get(r[0], 0) < int(scenario_filter.num_scenarios_per_type):
                per_type[r[0]] = per_type.get(r[0], 0) + 1
                kept.append(r)
        refs = kept
    limit = scenario_filter.limit_total_scenarios
    if limit is not None:
        if isinstance(limit, float) and not float(limit).is_integer():
            if not 0.0 < limit <= 1.0:
                raise ScenarioSelectionError(f"limit_total_scenarios fraction must be in (0, 1], got {limit}")
            refs = refs[: max(1, int(round(limit * len(refs))))]
        else:
            refs = refs[: int(limit)]
    return refs


class SyntheticScenarioBuilder(AbstractScenarioBuilder):
    """Synthetic scenarios for nuPlan's scripts (``scenario_builder=betop_synthetic``).

    :param suite: named suite of candidates (``mini``, ``test``, ``val``, ``train``), used when
        ``scenarios`` is None.
    :param scenarios: explicit candidate list, e.g. ``"cut_in:0-1,stop_and_go:3"``.
    :param vehicle_parameters: ego geometry (nuPlan's config group; the synthetic expert drove a Pacifica).
    """

    def __init__(self, suite: str = "mini", scenarios: Optional[str] = None, vehicle_parameters: Optional[VehicleParameters] = None) -> None:
        self._vehicle = vehicle_parameters
        self._suite = suite
        self._scenarios = scenarios
        self._candidates: List[ScenarioRef] = parse_scenarios(scenarios) if scenarios else _suite(suite)
        self._maps_db = InMemoryMapsDB()

    @classmethod
    def get_scenario_type(cls) -> Type[AbstractScenario]:
        """Inherited, see superclass."""
        return SyntheticScenario  # type: ignore[return-value]

    @property
    def candidates(self) -> List[ScenarioRef]:
        """:return: the (type, seed) candidates before filtering."""
        return list(self._candidates)

    def get_scenarios(self, scenario_filter: ScenarioFilter, worker: WorkerPool) -> List[AbstractScenario]:
        """Inherited, see superclass. Generation runs in this process (it is deterministic and cheap)."""
        refs = select_references(self._candidates, scenario_filter)
        scenarios: List[AbstractScenario] = []
        for scenario_type, seed in refs:
            log = generate(scenario_type, seed)
            if scenario_filter.map_names and log.map.name not in scenario_filter.map_names:
                continue
            scenarios.append(SyntheticScenario(log, self._maps_db, reference=(scenario_type, seed)))
        return scenarios

    def get_map_factory(self) -> AbstractMapFactory:
        """Inherited, see superclass."""
        return SyntheticMapFactory(self._maps_db, self._candidates)

    @property
    def repartition_strategy(self) -> RepartitionStrategy:
        """Inherited, see superclass: every worker can build any scenario from its (type, seed)."""
        return RepartitionStrategy.INLINE


def _suite(name: str) -> List[ScenarioRef]:
    return suite(name)
