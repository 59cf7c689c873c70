"""Hand-built scenarios, planners and a test-double controller for the simulator tests.

The road: two parallel lanes along +x (right lane centre y = 0, left lane y = 3.5), in three
pieces: lanes ``a_*`` on x in [-150, 60], traffic-light connectors ``c_*`` on [60, 80] with stop
lines at x = 60, lanes ``b_*`` on [80, 400]. Everyone moves at constant velocity along +x.

Everything a process pool needs (factories, score function) is module level, so it pickles
under ``spawn`` (pytest puts this folder on ``sys.path``, and spawned workers inherit it).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Dict, List, Optional, Sequence, Tuple, Union

import numpy as np

from betop_planner.common.state import AgentIndex, AgentType, EgoIndex, TrafficLightStatus
from betop_planner.history import SimulationHistory
from betop_planner.maps.map_model import Lane, Roadblock, RoadMap, StopLine
from betop_planner.planners.interface import AbstractPlanner, PlannerInitialization, PlannerInput
from betop_planner.scene import AgentTracks, ScenarioLog, TrafficLights
from betop_planner.trajectory import Trajectory

LANE_WIDTH = 3.5
LANE_Y = {"r": 0.0, "l": LANE_WIDTH}
STOP_LINE_X = 60.0
CONNECTOR_END_X = 80.0
ROUTE = ("rb_a", "rbc", "rb_b")
H, I, F = 20, 150, 80  # history, iterations, future steps of a full log
DT = 0.1


def _lane(lane_id: str, rb: str, side: str, x0: float, x1: float, connector: bool = False, **links) -> Lane:
    y = LANE_Y[side]
    xs = np.linspace(x0, x1, max(int((x1 - x0) / 10.0) + 1, 2))

    def line(dy: float) -> np.ndarray:
        return np.stack([xs, np.full_like(xs, y + dy)], -1)

    return Lane(
        lane_id,
        rb,
        line(0.0),
        line(LANE_WIDTH / 2),
        line(-LANE_WIDTH / 2),
        speed_limit=15.0,
        is_connector=connector,
        has_traffic_light=connector,
        **links,
    )


def straight_road() -> RoadMap:
    """:return: the two-lane road with a signalised connector section."""
    lanes = []
    for side in ("r", "l"):
        lanes += [
            _lane(f"a_{side}", "rb_a", side, -150.0, STOP_LINE_X, successors=(f"c_{side}",)),
            _lane(
                f"c_{side}",
                "rbc",
                side,
                STOP_LINE_X,
                CONNECTOR_END_X,
                True,
                predecessors=(f"a_{side}",),
                successors=(f"b_{side}",),
            ),
            _lane(f"b_{side}", "rb_b", side, CONNECTOR_END_X, 400.0, predecessors=(f"c_{side}",)),
        ]
    roadblocks = [
        Roadblock("rb_a", ("a_l", "a_r"), successors=("rbc",)),
        Roadblock("rbc", ("c_l", "c_r"), is_connector=True, predecessors=("rb_a",), successors=("rb_b",)),
        Roadblock("rb_b", ("b_l", "b_r"), predecessors=("rbc",)),
    ]
    stop_lines = [
        StopLine(
            f"stop_{side}",
            np.array([[STOP_LINE_X, -1.0], [STOP_LINE_X + 0.5, -1.0], [STOP_LINE_X + 0.5, 1.0], [STOP_LINE_X, 1.0]]) * np.array([1.0, LANE_WIDTH / 2])
            + np.array([0.0, y]),
            f"c_{side}",
        )
        for side, y in LANE_Y.items()
    ]
    return RoadMap("straight_two_lane", lanes, roadblocks, stop_lines=stop_lines)


@functools.lru_cache(maxsize=1)
def road() -> RoadMap:
    """:return: the road, built once per process (maps are immutable)."""
    return straight_road()


@dataclass(frozen=True)
class AgentSpec:
    """A constant-velocity agent along +x.

    :param id: track id.
    :param x: [m] box-centre x at iteration 0.
    :param y: [m] box-centre y.
    :param speed: [m/s] along +x.
    :param type: AgentType.
    :param size: (length, width).
    :param first_iteration: first iteration it is observed (negative: in the history).
    """

    id: str
    x: float
    y: float
    speed: float
    type: int = int(AgentType.VEHICLE)
    size: Tuple[float, float] = (4.5, 2.0)
    first_iteration: int = -H


def default_agents(ego_x: float = 0.0) -> List[AgentSpec]:
    """:param ego_x: ego rear-axle x at iteration 0. :return: a leader, a follower, a neighbour, a pedestrian, a late vehicle."""
    return [
        AgentSpec("lead", ego_x + 30.0, 0.0, 8.0),
        AgentSpec("follower", ego_x - 15.0, 0.0, 8.0),
        AgentSpec("left", ego_x + 5.0, LANE_WIDTH, 9.0),
        AgentSpec("ped", ego_x + 20.0, -4.5, 1.0, type=int(AgentType.PEDESTRIAN), size=(0.5, 0.5)),
        AgentSpec("late", ego_x - 40.0, LANE_WIDTH, 10.0, first_iteration=30),
    ]


def make_log(
    ego_speed: float = 8.0,
    ego_x: float = 0.0,
    agents: Optional[Sequence[AgentSpec]] = None,
    light: Union[TrafficLightStatus, np.ndarray] = TrafficLightStatus.GREEN,
    num_iterations: int = I,
    scenario_id: str = "straight/0000",
) -> ScenarioLog:
    """A log on :func:`road` with ego and agents at constant velocity.

    :param ego_speed: [m/s] ego speed along +x in the right lane.
    :param ego_x: [m] ego rear-axle x at iteration 0.
    :param agents: agents; default :func:`default_agents`.
    :param light: status of both connectors: one for the whole log, or [T] per log step.
    :param num_iterations: scenario iterations.
    :param scenario_id: id.
    :return: the log.
    """
    agents = default_agents(ego_x) if agents is None else list(agents)
    steps = H + num_iterations + F
    t = (np.arange(steps) - H) * DT  # [T] time relative to iteration 0
    ego = np.zeros((steps, EgoIndex.SIZE))
    ego[:, EgoIndex.X] = ego_x + ego_speed * t
    ego[:, EgoIndex.VX] = ego_speed
    n = len(agents)
    states = np.zeros((n, steps, AgentIndex.SIZE))
    valid = np.zeros((n, steps), dtype=bool)
    for j, a in enumerate(agents):
        states[j, :, AgentIndex.X] = a.x + a.speed * t
        states[j, :, AgentIndex.Y] = a.y
        states[j, :, AgentIndex.VX] = a.speed
        valid[j, H + a.first_iteration :] = True
    tracks = AgentTracks(
        np.array([a.id for a in agents], dtype=object),
        np.array([a.type for a in agents], dtype=np.int64),
        np.array([a.size for a in agents], dtype=np.float64).reshape(n, 2),
        states,
        valid,
    )
    status = np.broadcast_to(np.asarray(light, dtype=np.int64).reshape(-1, 1), (steps, 2))  # constant or [T]
    lights = TrafficLights(("c_r", "c_l"), status)
    return ScenarioLog(
        scenario_id=scenario_id,
        scenario_type=scenario_id.split("/")[0],
        map=road(),
        route_roadblock_ids=ROUTE,
        mission_goal=np.array([300.0, 0.0, 0.0]),
        ego=ego,
        agents=tracks,
        traffic_lights=lights,
        num_iterations=num_iterations,
    )


# ---------------------------------------------------------------------------------------------
# Test doubles: controller and planners
# ---------------------------------------------------------------------------------------------


class PerfectTrackingStub:
    """TEST DOUBLE of ``betop_planner.control.controller.PerfectTrackingController``: the next ego
    state is the trajectory's state one step after the present (nuPlan's perfect tracking)."""

    def step(self, ego_state: np.ndarray, trajectory: Trajectory, time_s: float, dt: float = DT) -> np.ndarray:
        """:param ego_state: unused. :param trajectory: plan. :param time_s: [s] now. :param dt: [s] step.
        :return: the plan's state at now + dt."""
        return trajectory.state_at(time_s + dt)


def constant_speed_trajectory(ego_state: np.ndarray, time_s: float, speed: float, num_steps: int = 80) -> Trajectory:
    """:param ego_state: present state. :param time_s: [s] now. :param speed: [m/s]. :param num_steps: steps.
    :return: a straight plan along the present heading."""
    s = speed * DT * np.arange(num_steps + 1)
    h = ego_state[EgoIndex.HEADING]
    states = np.zeros((num_steps + 1, EgoIndex.SIZE))
    states[:, EgoIndex.X] = ego_state[EgoIndex.X] + s * np.cos(h)
    states[:, EgoIndex.Y] = ego_state[EgoIndex.Y] + s * np.sin(h)
    states[:, EgoIndex.HEADING] = h
    states[:, EgoIndex.VX] = speed
    return Trajectory(states, time_s, DT)


class SpeedPlanner(AbstractPlanner):
    """Plans a straight line at a fixed speed (0 = stand still where you are); records what it saw.

    :param speed: [m/s] planned speed.
    """

    def __init__(self, speed: float = 8.0) -> None:
        self.speed = speed
        self.calls: List[int] = []
        self.buffer_lengths: List[Tuple[int, int]] = []
        self.first_scene = None
        self.scenes: List[object] = []
        self.keep_scenes = False
        self.initialized_with: List[str] = []

    def name(self) -> str:
        """:return: name."""
        return f"speed_{self.speed:g}"

    def initialize(self, initialization: PlannerInitialization) -> None:
        """:param initialization: recorded."""
        self.calls, self.buffer_lengths, self.first_scene, self.scenes = [], [], None, []
        self.initialized_with.append(initialization.scenario_id)

    def compute_planner_trajectory(self, current_input: PlannerInput) -> Trajectory:
        """:param current_input: scene. :return: the fixed-speed plan."""
        scene = current_input.scene
        self.calls.append(current_input.iteration)
        self.buffer_lengths.append((scene.ego_history.shape[0], scene.agents.num_steps))
        if self.first_scene is None:
            self.first_scene = scene
        if self.keep_scenes:
            self.scenes.append(scene)
        return constant_speed_trajectory(scene.ego_state, scene.time_s, self.speed)


class FailingPlanner(SpeedPlanner):
    """Plans like :class:`SpeedPlanner` until ``at_iteration``, then fails in the chosen way.

    :param mode: 'raise', 'nan', 'short', 'empty', 'late_start', 'not_a_trajectory', 'init'.
    :param at_iteration: first failing iteration.
    """

    def __init__(self, mode: str, at_iteration: int = 5, speed: float = 8.0) -> None:
        super().__init__(speed)
        self.mode = mode
        self.at_iteration = at_iteration

    def initialize(self, initialization: PlannerInitialization) -> None:
        """:param initialization: raises in mode 'init'."""
        super().initialize(initialization)
        if self.mode == "init":
            raise RuntimeError("cannot load weights")

    def compute_planner_trajectory(self, current_input: PlannerInput) -> Trajectory:
        """:param current_input: scene. :return: a good plan before ``at_iteration``, a bad one after."""
        good = super().compute_planner_trajectory(current_input)
        if current_input.iteration < self.at_iteration:
            return good
        if self.mode == "raise":
            raise RuntimeError("boom")
        if self.mode == "nan":
            states = good.states.copy()
            states[10, EgoIndex.X] = np.nan
            return Trajectory(states, good.start_time_s)
        if self.mode == "short":
            return Trajectory(good.states[:30], good.start_time_s)
        if self.mode == "empty":
            return Trajectory(np.zeros((0, EgoIndex.SIZE)), good.start_time_s)
        if self.mode == "late_start":
            return Trajectory(good.states, good.start_time_s + 0.5)
        if self.mode == "not_a_trajectory":
            return good.states  # type: ignore[return-value]
        raise ValueError(f"unknown failure mode {self.mode}")


class OraclePlanner(SpeedPlanner):
    """A ``requires_scenario`` planner: replays the log's ego future; records the hook order."""

    requires_scenario = True

    def __init__(self) -> None:
        super().__init__(0.0)
        self.log: Optional[ScenarioLog] = None
        self.events: List[str] = []

    def initialize_with_log(self, log: ScenarioLog) -> None:
        """:param log: the scenario."""
        self.log = log
        self.events.append("log")

    def initialize(self, initialization: PlannerInitialization) -> None:
        """:param initialization: recorded."""
        super().initialize(initialization)
        self.events.append("init")

    def compute_planner_trajectory(self, current_input: PlannerInput) -> Trajectory:
        """:param current_input: scene. :return: the log's ego from the present iteration."""
        k = self.log.step_index(current_input.iteration)
        return Trajectory(self.log.ego[k : k + 81], current_input.scene.time_s)


# ---------------------------------------------------------------------------------------------
# Module-level factories for the runner (picklable)
# ---------------------------------------------------------------------------------------------


class ScenarioAwarePlanner(SpeedPlanner):
    """Drives at 8 m/s, except in scenarios of type 'stopper' (stands still) and 'crasher' (raises)."""

    def name(self) -> str:
        """:return: name (independent of the scenario, as a planner's name must be)."""
        return "scenario_aware"

    def initialize(self, initialization: PlannerInitialization) -> None:
        """:param initialization: its scenario id picks the behaviour."""
        super().initialize(initialization)
        self._type = initialization.scenario_id.split("/")[0]

    def compute_planner_trajectory(self, current_input: PlannerInput) -> Trajectory:
        """:param current_input: scene. :return: the plan for this scenario's type."""
        if self._type == "crasher" and current_input.iteration == 7:
            raise RuntimeError("planner bug")
        self.speed = 0.0 if self._type == "stopper" else 8.0
        return super().compute_planner_trajectory(current_input)


def make_planner() -> AbstractPlanner:
    """:return: a fresh :class:`ScenarioAwarePlanner`."""
    return ScenarioAwarePlanner()


def make_controller() -> PerfectTrackingStub:
    """:return: the perfect-tracking test double."""
    return PerfectTrackingStub()


def log_from_spec(spec) -> ScenarioLog:
    """Scenario per spec: the seed sets ego and agent speeds; type 'broken' cannot be built.

    :param spec: a :class:`~betop_planner.sim.runner.ScenarioSpec`.
    :return: a short (40-iteration) log.
    """
    if spec.scenario_type == "broken":
        raise RuntimeError("generator bug")
    rng = np.random.default_rng(spec.seed)
    speed = float(rng.uniform(4.0, 10.0))
    agents = [AgentSpec("lead", 30.0, 0.0, float(rng.uniform(2.0, 9.0))), AgentSpec("left", 10.0, LANE_WIDTH, speed)]
    return make_log(ego_speed=speed, agents=agents, num_iterations=40, scenario_id=spec.scenario_id)


def score(history: SimulationHistory) -> Dict[str, float]:
    """A deterministic stand-in for the metrics: progress, final speed, gap to the lead vehicle.

    :param history: a run.
    :return: metric name -> value.
    """
    ego = history.ego
    lead = history.agents.states[0, :, AgentIndex.X]
    return {
        "progress_m": float(ego[-1, EgoIndex.X] - ego[0, EgoIndex.X]),
        "final_speed": float(ego[-1, EgoIndex.VX]),
        "min_gap_to_lead_m": float(np.min(lead - ego[:, EgoIndex.X])),
        "never": float("nan"),
    }
