"""The interactive closed loop inside nuPlan's simulator (``observation=betop_interactive_agents``).

A devkit observation over a synthetic scenario (:class:`~betop_planner.nuplan.world.scenario.SyntheticScenario`)
whose actors are moved by the scenario's own driver with the simulated ego among them: the core
policy :class:`~betop_planner.sim.interactive_agents.InteractiveAgents`, fed the ego state nuPlan's
history buffer holds at each iteration (the state before the controller moves it, as the core
simulator feeds it). Run it as CLS-R is run, with this observation in place of the IDM agents::

    run_simulation.py +simulation=closed_loop_reactive_agents observation=betop_interactive_agents \
        scenario_builder=betop_synthetic planner=betop ...

nuPlan's metric engine then scores it as it scores CLS-R.
"""

from __future__ import annotations

from typing import Optional, Type

import numpy as np
from nuplan.planning.scenario_builder.abstract_scenario import AbstractScenario
from nuplan.planning.simulation.history.simulation_history_buffer import SimulationHistoryBuffer
from nuplan.planning.simulation.observation.abstract_observation import AbstractObservation
from nuplan.planning.simulation.observation.observation_type import DetectionsTracks, Observation
from nuplan.planning.simulation.simulation_time_controller.simulation_iteration import SimulationIteration

from betop_planner.nuplan.conversions import ego_state_to_array, time_point_of_index, tracks_to_tracked_objects
from betop_planner.scene import AgentTracks
from betop_planner.sim.interactive_agents import InteractiveAgents


class BetopInteractiveAgents(AbstractObservation):
    """The synthetic scenario's actors, re-driven with the simulated ego as a participant.

    :param scenario: a synthetic scenario (it must hold the core log: ``scenario.log``).
    """

    def __init__(self, scenario: AbstractScenario) -> None:
        log = getattr(scenario, "log", None)
        if log is None:
            raise ValueError(
                f"observation betop_interactive_agents needs a synthetic scenario (scenario_builder=betop_synthetic), got {type(scenario).__name__}"
            )
        self._scenario = scenario
        self._log = log
        self._policy: Optional[InteractiveAgents] = None
        self._states = np.zeros_like(log.agents.states)  # [N, T, 5] what the actors did so far
        self._valid = np.zeros_like(log.agents.valid)  # [N, T]
        self._k = log.step_index(0)

    def reset(self) -> None:
        """Inherited: forget the run (``initialize`` starts the next)."""
        self._policy = None
        self._states[:] = 0.0
        self._valid[:] = False
        self._k = self._log.step_index(0)

    def observation_type(self) -> Type[Observation]:
        """:return: tracked boxes, as nuPlan's IDM agents give."""
        return DetectionsTracks  # type: ignore[return-value]

    def initialize(self) -> None:
        """Start the driver from the scenario's set-up and bring it to iteration 0."""
        self.reset()
        self._policy = InteractiveAgents()
        k = self._k
        self._states[:, k], self._valid[:, k] = self._policy.initialize(self._log, self._log.ego[k])

    def get_observation(self) -> DetectionsTracks:
        """:return: the actors at the present iteration."""
        tracks = AgentTracks(self._log.agents.ids, self._log.agents.types, self._log.agents.sizes, self._states, self._valid)
        return DetectionsTracks(tracks_to_tracked_objects(tracks, self._k, time_point_of_index(self._k)))

    def update_observation(self, iteration: SimulationIteration, next_iteration: SimulationIteration, history: SimulationHistoryBuffer) -> None:
        """Move the actors one step, reacting to the ego state of ``iteration`` (the buffer's latest).

        :param iteration: the present iteration. :param next_iteration: the next one.
        :param history: nuPlan's history buffer (its current ego state is ego at ``iteration``).
        """
        if self._policy is None:
            raise RuntimeError("BetopInteractiveAgents.update_observation called before initialize")
        ego_state, _ = history.current_state
        states, valid = self._policy.propagate(int(iteration.index), ego_state_to_array(ego_state))
        self._k = self._log.step_index(int(next_iteration.index))
        self._states[:, self._k], self._valid[:, self._k] = states, valid
