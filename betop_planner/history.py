"""What one simulation run leaves behind: the input of every metric."""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum
from typing import Dict, List, Optional

import numpy as np

from betop_planner.scene import AgentTracks, ScenarioLog, Scene
from betop_planner.trajectory import Trajectory


class Challenge(str, Enum):
    """nuPlan's three challenges."""

    OPEN_LOOP = "open_loop_boxes"
    CLOSED_LOOP_NONREACTIVE = "closed_loop_nonreactive_agents"
    CLOSED_LOOP_REACTIVE = "closed_loop_reactive_agents"
    #: not nuPlan's: the scenario's own driver moves the actors with the simulated ego among them
    CLOSED_LOOP_INTERACTIVE = "closed_loop_interactive_agents"

    @classmethod
    def parse(cls, value: str) -> "Challenge":
        """:param value: a challenge name or its short form (ols, cls_nr, cls_r, cls_i). :return: the challenge."""
        short = {"ols": cls.OPEN_LOOP, "cls_nr": cls.CLOSED_LOOP_NONREACTIVE, "cls_r": cls.CLOSED_LOOP_REACTIVE, "cls_i": cls.CLOSED_LOOP_INTERACTIVE}
        if value in short:
            return short[value]
        try:
            return cls(value)
        except ValueError:
            names = [c.value for c in cls] + list(short)
            raise ValueError(f"unknown challenge '{value}'; choose one of {names}") from None


@dataclass(frozen=True)
class SimulationHistory:
    """States of one scenario run, one entry per iteration (0 .. num_iterations-1).

    :param log: the scenario log (expert ego, map, route, lights).
    :param challenge: which challenge produced it.
    :param ego: [I, EgoIndex.SIZE] simulated ego states (the expert's in open loop).
    :param agents: simulated agent tracks over the I iterations (log replay or IDM).
    :param trajectories: the planner's output at each of its I-1 calls.
    :param planner_name: planner name.
    :param step_times_s: [I-1] wall time of each planner call.
    :param failure: why the run stopped early, or None.
    """

    log: ScenarioLog
    challenge: Challenge
    ego: np.ndarray
    agents: AgentTracks
    trajectories: List[Trajectory]
    planner_name: str
    step_times_s: np.ndarray
    failure: Optional[str] = None
    report: Dict[str, object] = field(default_factory=dict)

    @property
    def num_iterations(self) -> int:
        """:return: I, number of simulated iterations."""
        return self.ego.shape[0]

    @property
    def times_s(self) -> np.ndarray:
        """:return: [I] scenario time of each iteration."""
        return np.arange(self.num_iterations) * self.log.dt

    @property
    def expert_ego(self) -> np.ndarray:
        """:return: [I, EgoIndex.SIZE] the expert's ego states over the same iterations."""
        k = self.log.num_history
        return self.log.ego[k : k + self.num_iterations]

    def scene_at(self, iteration: int) -> Scene:
        """The scene the planner saw at an iteration: simulated past, the log's past before iteration 0.

        :param iteration: 0 .. num_iterations-1.
        :return: the scene (21-state history buffer).
        """
        if not 0 <= iteration < self.num_iterations:
            raise ValueError(f"iteration {iteration} outside [0, {self.num_iterations})")
        h = self.log.num_history
        ego = np.concatenate([self.log.ego[:h], self.ego])  # [h + I, EgoIndex.SIZE]
        states = np.concatenate([self.log.agents.states[:, :h], self.agents.states], axis=1)
        valid = np.concatenate([self.log.agents.valid[:, :h], self.agents.valid], axis=1)
        window = slice(iteration, iteration + h + 1)
        return Scene(
            scenario_id=self.log.scenario_id,
            iteration=iteration,
            time_s=iteration * self.log.dt,
            map=self.log.map,
            route_roadblock_ids=self.log.route_roadblock_ids,
            mission_goal=self.log.mission_goal,
            ego_history=ego[window],
            agents=AgentTracks(self.agents.ids, self.agents.types, self.agents.sizes, states[:, window], valid[:, window]),
            traffic_lights=self.log.traffic_lights.at(h + iteration),
        )
