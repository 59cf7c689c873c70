"""The single contract between scenario sources, planners, training and the simulator.

A :class:`ScenarioLog` is a whole recorded (or generated) scenario at 10 Hz: 2 s of history
before the first iteration, the 15 s scenario itself and 8 s of future after the last one.
A :class:`Scene` is what a planner sees at one iteration. Both hold arrays, not objects per point.

Time indexing of a log: index ``NUM_HISTORY_STEPS + i`` is scenario iteration ``i``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Dict, Optional, Tuple

import numpy as np

from betop_planner.common.state import (
    DT,
    NUM_FUTURE_STEPS,
    NUM_HISTORY_STEPS,
    NUM_ITERATIONS,
    AgentIndex,
    AgentType,
    EgoIndex,
    TrafficLightStatus,
)
from betop_planner.maps.map_model import RoadMap


class SceneError(ValueError):
    """A scene or log is malformed (wrong shapes, non-finite valid states, unknown ids)."""


@dataclass(frozen=True)
class AgentTracks:
    """Tracks of N agents over T steps.

    :param ids: [N] unique track ids (str).
    :param types: [N] AgentType values.
    :param sizes: [N, 2] box (length, width), constant per track.
    :param states: [N, T, AgentIndex.SIZE] box-centre pose and world-frame velocity.
    :param valid: [N, T] True where the agent is observed.
    """

    ids: np.ndarray
    types: np.ndarray
    sizes: np.ndarray
    states: np.ndarray
    valid: np.ndarray

    def __post_init__(self) -> None:
        ids = np.asarray(self.ids, dtype=object)
        n = len(ids)
        types = np.asarray(self.types, dtype=np.int64).reshape(n)
        sizes = np.asarray(self.sizes, dtype=np.float64).reshape(n, 2)
        states = np.asarray(self.states, dtype=np.float64)
        valid = np.asarray(self.valid, dtype=bool)
        if states.ndim != 3 or states.shape[0] != n or states.shape[2] != AgentIndex.SIZE:
            raise SceneError(f"agent states must be [N={n}, T, {int(AgentIndex.SIZE)}], got {states.shape}")
        if valid.shape != states.shape[:2]:
            raise SceneError(f"agent valid mask must be {states.shape[:2]}, got {valid.shape}")
        if len(set(ids.tolist())) != n:
            raise SceneError("agent track ids must be unique")
        known = {int(t) for t in AgentType}
        bad = [int(t) for t in types if int(t) not in known]
        if bad:
            raise SceneError(f"unknown agent types {sorted(set(bad))}")
        for name, value in (("ids", ids), ("types", types), ("sizes", sizes), ("states", states), ("valid", valid)):
            object.__setattr__(self, name, value)

    @property
    def num_agents(self) -> int:
        """:return: N."""
        return len(self.ids)

    @property
    def num_steps(self) -> int:
        """:return: T."""
        return self.states.shape[1]

    def slice_time(self, start: int, stop: int) -> "AgentTracks":
        """:param start: first step. :param stop: one past the last step. :return: tracks over [start, stop)."""
        return AgentTracks(self.ids, self.types, self.sizes, self.states[:, start:stop], self.valid[:, start:stop])

    def select(self, index: np.ndarray) -> "AgentTracks":
        """:param index: [K] agent indices or [N] bool mask. :return: tracks of the selected agents."""
        return AgentTracks(self.ids[index], self.types[index], self.sizes[index], self.states[index], self.valid[index])

    @staticmethod
    def empty(num_steps: int) -> "AgentTracks":
        """:param num_steps: T. :return: tracks with no agents."""
        return AgentTracks(
            np.zeros(0, dtype=object),
            np.zeros(0, dtype=np.int64),
            np.zeros((0, 2)),
            np.zeros((0, num_steps, AgentIndex.SIZE)),
            np.zeros((0, num_steps), dtype=bool),
        )


@dataclass(frozen=True)
class TrafficLights:
    """Status of the traffic lights guarding lane connectors over time.

    :param lane_ids: [K] lane connector ids.
    :param status: [T, K] TrafficLightStatus values.
    """

    lane_ids: Tuple[str, ...]
    status: np.ndarray

    def __post_init__(self) -> None:
        status = np.asarray(self.status, dtype=np.int64)
        if status.ndim != 2 or status.shape[1] != len(self.lane_ids):
            raise SceneError(f"traffic light status must be [T, {len(self.lane_ids)}], got {status.shape}")
        object.__setattr__(self, "lane_ids", tuple(self.lane_ids))
        object.__setattr__(self, "status", status)

    def at(self, step: int) -> Dict[str, TrafficLightStatus]:
        """:param step: time index. :return: lane connector id -> status at that step."""
        return {lid: TrafficLightStatus(int(s)) for lid, s in zip(self.lane_ids, self.status[step])}

    def slice_time(self, start: int, stop: int) -> "TrafficLights":
        """:param start: first step. :param stop: one past the last. :return: lights over [start, stop)."""
        return TrafficLights(self.lane_ids, self.status[start:stop])


@dataclass(frozen=True)
class ScenarioLog:
    """A complete scenario.

    :param scenario_id: unique name, e.g. ``"unprotected_left_turn/0042"``.
    :param scenario_type: scenario type name.
    :param map: the road map.
    :param route_roadblock_ids: ego's route (roadblocks and roadblock connectors, driving order).
    :param mission_goal: [3] goal pose of ego.
    :param ego: [T, EgoIndex.SIZE] expert ego states (rear axle).
    :param agents: tracks of all other agents over the same T steps.
    :param traffic_lights: light status over the same T steps.
    :param num_history: steps before iteration 0.
    :param num_iterations: scenario iterations.
    :param dt: [s] step.
    :param metadata: free-form facts about how the log was made (seed, generator parameters, outcome).
    """

    scenario_id: str
    scenario_type: str
    map: RoadMap
    route_roadblock_ids: Tuple[str, ...]
    mission_goal: np.ndarray
    ego: np.ndarray
    agents: AgentTracks
    traffic_lights: TrafficLights
    num_history: int = NUM_HISTORY_STEPS
    num_iterations: int = NUM_ITERATIONS
    dt: float = DT
    metadata: Dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        ego = np.asarray(self.ego, dtype=np.float64)
        if ego.ndim != 2 or ego.shape[1] != EgoIndex.SIZE:
            raise SceneError(f"ego states must be [T, {int(EgoIndex.SIZE)}], got {ego.shape}")
        if not np.isfinite(ego).all():
            raise SceneError(f"scenario '{self.scenario_id}': ego states hold non-finite values")
        t = ego.shape[0]
        if t < self.num_history + self.num_iterations:
            raise SceneError(f"scenario '{self.scenario_id}': {t} steps cannot hold {self.num_history} history + {self.num_iterations} iterations")
        if self.agents.num_steps != t:
            raise SceneError(f"agent tracks span {self.agents.num_steps} steps, ego spans {t}")
        if self.traffic_lights.status.shape[0] != t:
            raise SceneError(f"traffic lights span {self.traffic_lights.status.shape[0]} steps, ego spans {t}")
        if not self.route_roadblock_ids:
            raise SceneError(f"scenario '{self.scenario_id}' has an empty route")
        for rb in self.route_roadblock_ids:
            self.map.roadblock(rb)
        if not np.isfinite(self.agents.states[self.agents.valid]).all():
            raise SceneError(f"scenario '{self.scenario_id}': valid agent states hold non-finite values")
        object.__setattr__(self, "ego", ego)
        object.__setattr__(self, "route_roadblock_ids", tuple(self.route_roadblock_ids))
        object.__setattr__(self, "mission_goal", np.asarray(self.mission_goal, dtype=np.float64).reshape(3))

    @property
    def num_steps(self) -> int:
        """:return: T, total steps of the log."""
        return self.ego.shape[0]

    def step_index(self, iteration: int) -> int:
        """:param iteration: scenario iteration. :return: index into the log's time axis."""
        if not 0 <= iteration < self.num_iterations:
            raise SceneError(f"iteration {iteration} outside [0, {self.num_iterations})")
        return self.num_history + iteration

    def scene_at(self, iteration: int, ego_history: Optional[np.ndarray] = None) -> "Scene":
        """The planner's view of the log at an iteration, with the logged (expert) past.

        :param iteration: scenario iteration.
        :param ego_history: [H+1, EgoIndex.SIZE] replaces the logged ego past (closed loop).
        :return: the scene.
        """
        k = self.step_index(iteration)
        start = k - self.num_history
        ego_hist = self.ego[start : k + 1] if ego_history is None else ego_history
        return Scene(
            scenario_id=self.scenario_id,
            iteration=iteration,
            time_s=iteration * self.dt,
            map=self.map,
            route_roadblock_ids=self.route_roadblock_ids,
            mission_goal=self.mission_goal,
            ego_history=ego_hist,
            agents=self.agents.slice_time(start, k + 1),
            traffic_lights=self.traffic_lights.at(k),
        )

    def future_ego(self, iteration: int, num_steps: int = NUM_FUTURE_STEPS) -> np.ndarray:
        """:param iteration: scenario iteration. :param num_steps: horizon. :return: [num_steps, EgoIndex.SIZE] expert future after it."""
        k = self.step_index(iteration)
        return self.ego[k + 1 : k + 1 + num_steps]

    def future_agents(self, iteration: int, num_steps: int = NUM_FUTURE_STEPS) -> AgentTracks:
        """:param iteration: scenario iteration. :param num_steps: horizon. :return: agent tracks after it."""
        k = self.step_index(iteration)
        return self.agents.slice_time(k + 1, k + 1 + num_steps)


@dataclass(frozen=True)
class Scene:
    """What a planner sees at one iteration.

    :param scenario_id: scenario name.
    :param iteration: scenario iteration.
    :param time_s: [s] time since iteration 0.
    :param map: the road map.
    :param route_roadblock_ids: ego's route.
    :param mission_goal: [3] goal pose.
    :param ego_history: [H+1, EgoIndex.SIZE] ego states, oldest first, last = present.
    :param agents: agent tracks over the same H+1 steps (last = present).
    :param traffic_lights: lane connector id -> status at present.
    """

    scenario_id: str
    iteration: int
    time_s: float
    map: RoadMap
    route_roadblock_ids: Tuple[str, ...]
    mission_goal: np.ndarray
    ego_history: np.ndarray
    agents: AgentTracks
    traffic_lights: Dict[str, TrafficLightStatus]

    def __post_init__(self) -> None:
        ego = np.asarray(self.ego_history, dtype=np.float64)
        if ego.ndim != 2 or ego.shape[1] != EgoIndex.SIZE or ego.shape[0] < 1:
            raise SceneError(f"ego history must be [H+1>=1, {int(EgoIndex.SIZE)}], got {ego.shape}")
        if self.agents.num_steps != ego.shape[0]:
            raise SceneError(f"agent history spans {self.agents.num_steps} steps, ego history {ego.shape[0]}")
        object.__setattr__(self, "ego_history", ego)

    @property
    def ego_state(self) -> np.ndarray:
        """:return: [EgoIndex.SIZE] present ego state."""
        return self.ego_history[-1]
