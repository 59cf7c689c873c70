"""What the BeTop planner keeps for one scenario, built in ``initialize()``: the map, the route,
PDM's scorer on it (or why there is none), the route's centreline around ego and the agents ego
has already collided with (PDM's observation leaves them out afterwards, as tuplan_garage does).
"""

from __future__ import annotations

from typing import Optional, Set, Tuple

import numpy as np

from betop_planner.common.geometry import project_points
from betop_planner.common.state import EgoIndex
from betop_planner.common.vehicle import PACIFICA, VehicleParameters
from betop_planner.maps.map_model import MapError, RoadMap
from betop_planner.metrics.pdm_scorer import PDMScorer, PDMScorerConfig
from betop_planner.planners.interface import PlannerInitialization
from betop_planner.planners.pdm.proposals import ProposalConfig, ProposalPaths, build_proposal_paths

REANCHOR_DISTANCE = 3.0  # [m] rebuild the centreline when ego is farther from it (PDM-Closed's value)
CENTRELINE_MARGIN = 10.0  # [m] of centreline kept behind ego and past the farthest reach


class ScenarioContext:
    """One scenario's map, route, scorer and route centreline (see the module docstring).

    :param road_map: the map (None before the first ``initialize``).
    :param route: the route's roadblock ids.
    :param scorer: PDM's scorer on the route, or None (no route, or the PDM term is not asked for).
    :param pdm_term_off: why the contingency scorer goes without its PDM term ("" when it does not).
    """

    def __init__(
        self, road_map: Optional[RoadMap] = None, route: Tuple[str, ...] = (), scorer: Optional[PDMScorer] = None, pdm_term_off: str = ""
    ) -> None:
        self.road_map = road_map
        self.route = route
        self.scorer = scorer
        self.pdm_term_off = pdm_term_off
        self.collided: Set[str] = set()
        self._paths: Optional[ProposalPaths] = None
        self._station_memo: Optional[Tuple[bytes, float, float]] = None

    @staticmethod
    def build(
        initialization: PlannerInitialization, needs_scorer: bool, scorer_required: bool, vehicle: VehicleParameters = PACIFICA
    ) -> "ScenarioContext":
        """The context of a new scenario.

        :param initialization: map, route, goal.
        :param needs_scorer: a PDM scorer is asked for (the PDM term, or "pdm" selection).
        :param scorer_required: without one the planner cannot rank ("pdm" selection): a route
            that is empty or not on the map raises; otherwise the context records why there is none.
        :param vehicle: ego geometry.
        :return: the context.
        :raises MapError: no scorer can be built and ``scorer_required``.
        """
        road_map, route = initialization.map, tuple(initialization.route_roadblock_ids)
        scorer, off = None, ""
        if needs_scorer:
            try:
                if not route:
                    raise MapError(f"BeTop planner (pdm scoring) got an empty route for scenario '{initialization.scenario_id}'")
                scorer = PDMScorer(road_map, route, PDMScorerConfig(), vehicle)
            except MapError as error:
                if scorer_required:
                    raise
                # without a route on the map (no on-route lanes, no progress reference) the
                # contingency scorer goes without its PDM term and says so in the report
                off = "no route" if not route else str(error)
        return ScenarioContext(road_map, route, scorer, off)

    def centreline(self, ego: np.ndarray, reach: float) -> np.ndarray:
        """The route centreline around ego (PDM's progress reference), rebuilt when ego left it.

        :param ego: [>= 3] ego state (x, y, heading first). :param reach: [m] how far ahead it must go.
        :return: [Q, 2] points.
        """
        pose = ego[: EgoIndex.HEADING + 1]
        s_ego = self._route_station(pose, REANCHOR_DISTANCE)
        if s_ego is None:
            assert self.road_map is not None  # a scorer (and so a centreline) exists only with a map
            self._paths, self._station_memo = build_proposal_paths(self.road_map, self.route, pose, ProposalConfig()), None
            s_ego = self._route_station(pose, np.inf)
        assert self._paths is not None and s_ego is not None  # just built, and ego lies at a finite offset from it
        centreline, _ = self._paths.route.window(s_ego - CENTRELINE_MARGIN, s_ego + reach + CENTRELINE_MARGIN)
        return centreline

    def _route_station(self, pose: np.ndarray, max_offset: float) -> Optional[float]:
        """Ego's station along the current route path, None when there is none or ego lies more
        than ``max_offset`` [m] from it (the path is then dropped).

        The projection onto the whole route is the costliest part of a window and a step asks for
        two windows from the same pose: the last answer is kept per pose (and forgotten with the path).
        """
        if self._paths is None:
            return None
        key = pose.tobytes()
        if self._station_memo is None or self._station_memo[0] != key:
            s, d, _ = project_points(self._paths.route.polyline, pose[:2])
            self._station_memo = (key, float(s), abs(float(d)))
        _, s_ego, offset = self._station_memo
        if offset > max_offset:
            self._paths, self._station_memo = None, None
            return None
        return s_ego
