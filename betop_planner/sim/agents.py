"""Agent policies of the simulator: log replay (non-reactive) and nuPlan-style IDM agents (reactive).

Both policies answer the same two questions: where are the agents at iteration 0, and where are
they one step later given where ego is now. Agent rows always follow the log's agent order, so a
simulated :class:`~betop_planner.scene.AgentTracks` lines up with the log's tracks row by row.

The reactive policy is :class:`~betop_planner.sim.idm_agents.IDMAgents`.
"""

from __future__ import annotations

import abc
from typing import Dict, Optional, Tuple

import numpy as np
from shapely.geometry import Polygon

from betop_planner.common.geometry import box_corners
from betop_planner.common.state import EgoIndex
from betop_planner.common.vehicle import PACIFICA, VehicleParameters, rear_axle_to_center
from betop_planner.scene import ScenarioLog


class AgentPolicyError(ValueError):
    """An agent policy was configured with a bad value or used out of order."""


def ego_footprint(ego_state: np.ndarray, vehicle: VehicleParameters = PACIFICA) -> Polygon:
    """Ego's box as a polygon.

    :param ego_state: [EgoIndex.SIZE] rear-axle state.
    :param vehicle: ego geometry.
    :return: the oriented box around ego.
    """
    centre = rear_axle_to_center(np.asarray(ego_state, dtype=np.float64)[: EgoIndex.HEADING + 1], vehicle)
    return Polygon(box_corners(centre, vehicle.length, vehicle.width))


class AgentPolicy(abc.ABC):
    """How the simulator moves the agents of a log.

    The simulator calls :meth:`initialize` once, then :meth:`propagate` once per iteration step.
    """

    @abc.abstractmethod
    def initialize(self, log: ScenarioLog, ego_state: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """Start a run.

        :param log: the scenario.
        :param ego_state: [EgoIndex.SIZE] ego at iteration 0.
        :return: (states [N, AgentIndex.SIZE], valid [N]) of the log's N agents at iteration 0.
        """

    @abc.abstractmethod
    def propagate(self, iteration: int, ego_state: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """Advance the agents from ``iteration`` to ``iteration + 1``.

        :param iteration: the iteration the agents are at now.
        :param ego_state: [EgoIndex.SIZE] ego at ``iteration`` (what the agents react to).
        :return: (states [N, AgentIndex.SIZE], valid [N]) at ``iteration + 1``.
        """

    def report(self) -> Dict[str, object]:
        """:return: facts about the run so far (counts of simulated / dropped agents)."""
        return {}


class LogReplayAgents(AgentPolicy):
    """Non-reactive agents: every agent is where the log says (nuPlan's ``TracksObservation``)."""

    def __init__(self) -> None:
        self._log: Optional[ScenarioLog] = None

    def initialize(self, log: ScenarioLog, ego_state: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """:param log: the scenario. :param ego_state: unused. :return: logged states and mask at iteration 0."""
        self._log = log
        k = log.step_index(0)
        return log.agents.states[:, k], log.agents.valid[:, k]

    def propagate(self, iteration: int, ego_state: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """:param iteration: present iteration. :param ego_state: unused. :return: logged states and mask one step later."""
        if self._log is None:
            raise AgentPolicyError("LogReplayAgents.propagate called before initialize")
        k = self._log.step_index(iteration + 1)
        return self._log.agents.states[:, k], self._log.agents.valid[:, k]
