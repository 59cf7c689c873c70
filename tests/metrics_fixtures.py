"""Hand-built maps, logs and histories for the metric tests.

Map ``straight``: three 100 m segments of a two-lane eastbound road (lanes ``a<k>`` centred on
y = 0 and ``b<k>`` on y = 4, 4 m wide, in roadblocks ``rb<k>``) and one westbound lane ``o0`` on
y = -4 (roadblock ``rbo``) spanning x in [0, 300].
"""

from __future__ import annotations

from typing import List, Optional, Sequence

import numpy as np

from betop_planner.common.geometry import offset_polyline
from betop_planner.common.kinematics import ego_states_from_poses
from betop_planner.common.state import DT, NUM_FUTURE_STEPS, NUM_HISTORY_STEPS, NUM_ITERATIONS, AgentIndex, EgoIndex
from betop_planner.history import Challenge, SimulationHistory
from betop_planner.maps.map_model import Lane, Roadblock, RoadMap
from betop_planner.scene import AgentTracks, ScenarioLog, TrafficLights
from betop_planner.trajectory import Trajectory

SEGMENT = 100.0
LANE_WIDTH = 4.0
TOTAL_STEPS = NUM_HISTORY_STEPS + NUM_ITERATIONS + NUM_FUTURE_STEPS


def _lane(lane_id: str, rb: str, x0: float, x1: float, y: float, speed_limit: Optional[float], **kw) -> Lane:
    xs = np.linspace(x0, x1, 11)
    c = np.stack([xs, np.full_like(xs, y)], -1)
    sign = 1.0 if x1 > x0 else -1.0  # left is +y when driving east
    return Lane(
        id=lane_id,
        roadblock_id=rb,
        centerline=c,
        left_boundary=c + [0.0, sign * LANE_WIDTH / 2],
        right_boundary=c - [0.0, sign * LANE_WIDTH / 2],
        speed_limit=speed_limit,
        **kw,
    )


def straight_map(speed_limit: Optional[float] = 15.0) -> RoadMap:
    """:param speed_limit: [m/s] limit of every lane. :return: the map described in the module docstring."""
    lanes: List[Lane] = []
    blocks: List[Roadblock] = []
    for k in range(3):
        x0, x1 = k * SEGMENT, (k + 1) * SEGMENT
        for name, y in (("a", 0.0), ("b", 4.0)):
            lanes.append(
                _lane(
                    f"{name}{k}",
                    f"rb{k}",
                    x0,
                    x1,
                    y,
                    speed_limit,
                    predecessors=(f"{name}{k - 1}",) if k > 0 else (),
                    successors=(f"{name}{k + 1}",) if k < 2 else (),
                )
            )
        blocks.append(
            Roadblock(
                f"rb{k}",
                (f"b{k}", f"a{k}"),
                predecessors=(f"rb{k - 1}",) if k > 0 else (),
                successors=(f"rb{k + 1}",) if k < 2 else (),
            )
        )
    lanes.append(_lane("o0", "rbo", 3 * SEGMENT, 0.0, -4.0, speed_limit))
    blocks.append(Roadblock("rbo", ("o0",)))
    return RoadMap("straight", lanes, blocks)


def _lane_from_centerline(lane_id: str, rb: str, c: np.ndarray, speed_limit: Optional[float], **kw) -> Lane:
    return Lane(
        id=lane_id,
        roadblock_id=rb,
        centerline=c,
        left_boundary=offset_polyline(c, LANE_WIDTH / 2),
        right_boundary=offset_polyline(c, -LANE_WIDTH / 2),
        speed_limit=speed_limit,
        **kw,
    )


JUNCTION_RADIUS = 15.0


def junction_map(limit_in: Optional[float] = 10.0, limit_straight: Optional[float] = 15.0, limit_left: Optional[float] = 8.0) -> RoadMap:
    """A fork: lane ``in`` (x 0 -> 100 on y = 0) feeds connector ``c_s`` (straight to x = 130, then lane
    ``out_s`` to x = 230) and connector ``c_l`` (a 15 m radius left turn to (115, 15), then lane ``out_l``
    north to y = 115). The two connectors overlap near their start; they carry no speed limit.

    :param limit_in: [m/s] limit of ``in``. :param limit_straight: of ``out_s``. :param limit_left: of ``out_l``.
    :return: the map.
    """
    xs = np.linspace(0.0, 100.0, 11)
    c_in = np.stack([xs, np.zeros_like(xs)], -1)
    c_s = np.stack([np.linspace(100.0, 130.0, 7), np.zeros(7)], -1)
    u = np.linspace(0.0, np.pi / 2, 13)
    c_l = np.stack([100.0 + JUNCTION_RADIUS * np.sin(u), JUNCTION_RADIUS * (1.0 - np.cos(u))], -1)
    c_os = np.stack([np.linspace(130.0, 230.0, 11), np.zeros(11)], -1)
    c_ol = np.stack([np.full(11, 100.0 + JUNCTION_RADIUS), np.linspace(JUNCTION_RADIUS, 115.0, 11)], -1)
    lanes = [
        _lane_from_centerline("in", "rb_in", c_in, limit_in, successors=("c_s", "c_l")),
        _lane_from_centerline("c_s", "rbc_s", c_s, None, predecessors=("in",), successors=("out_s",), is_connector=True),
        _lane_from_centerline("c_l", "rbc_l", c_l, None, predecessors=("in",), successors=("out_l",), is_connector=True),
        _lane_from_centerline("out_s", "rb_out_s", c_os, limit_straight, predecessors=("c_s",)),
        _lane_from_centerline("out_l", "rb_out_l", c_ol, limit_left, predecessors=("c_l",)),
    ]
    blocks = [
        Roadblock("rb_in", ("in",), successors=("rbc_s", "rbc_l")),
        Roadblock("rbc_s", ("c_s",), is_connector=True, predecessors=("rb_in",), successors=("rb_out_s",)),
        Roadblock("rbc_l", ("c_l",), is_connector=True, predecessors=("rb_in",), successors=("rb_out_l",)),
        Roadblock("rb_out_s", ("out_s",), predecessors=("rbc_s",)),
        Roadblock("rb_out_l", ("out_l",), predecessors=("rbc_l",)),
    ]
    return RoadMap("junction", lanes, blocks)


def left_turn_xy(speed: float, num_steps: int, x0: float = 40.0) -> np.ndarray:
    """Rear-axle positions and headings of a constant-speed drive along ``in``, ``c_l`` and ``out_l``.

    :param speed: [m/s]. :param num_steps: T. :param x0: start x on ``in``. :return: [T, 3] poses.
    """
    s = x0 + speed * DT * np.arange(num_steps)  # station from x = 0 on lane in
    arc = JUNCTION_RADIUS * np.pi / 2
    u = np.clip(s - 100.0, 0.0, arc) / JUNCTION_RADIUS
    x = np.where(s < 100.0, s, 100.0 + JUNCTION_RADIUS * np.sin(u))
    y = np.where(s < 100.0, 0.0, JUNCTION_RADIUS * (1.0 - np.cos(u)))
    beyond = np.maximum(s - 100.0 - arc, 0.0)
    y = y + beyond
    heading = np.where(s < 100.0, 0.0, u)
    return np.stack([x, y, heading], -1)


def route_log(road_map: RoadMap, expert: np.ndarray, route: Sequence[str], agents: Optional[AgentTracks] = None) -> ScenarioLog:
    """:param road_map: map. :param expert: [TOTAL_STEPS, EgoIndex.SIZE]. :param route: roadblock ids.
    :param agents: log tracks. :return: a log over any map and route."""
    if agents is None:
        agents = AgentTracks.empty(len(expert))
    lights = TrafficLights((), np.zeros((len(expert), 0), dtype=np.int64))
    return ScenarioLog("junction/0", "junction", road_map, tuple(route), np.array([200.0, 0.0, 0.0]), expert, agents, lights)


def ego_from_xy(xy: np.ndarray, heading: Optional[np.ndarray] = None, dt: float = DT) -> np.ndarray:
    """Full rear-axle ego states along timed positions.

    :param xy: [T, 2] rear-axle positions.
    :param heading: [T] headings; along the motion when None (0 when standing).
    :param dt: [s] step.
    :return: [T, EgoIndex.SIZE].
    """
    xy = np.asarray(xy, dtype=np.float64)
    if heading is None:
        heading = np.zeros(len(xy))
    poses = np.concatenate([xy, np.asarray(heading, dtype=np.float64)[:, None]], -1)
    return ego_states_from_poses(poses, dt)


def constant_speed_ego(x0: float, speed: float, y: float = 0.0, num_steps: int = TOTAL_STEPS, t0: int = 0) -> np.ndarray:
    """:param x0: x at step ``t0``. :param speed: [m/s] eastward. :param y: lateral position. :param num_steps: T.
    :param t0: step at which ego is at x0. :return: [T, EgoIndex.SIZE] eastbound states."""
    t = (np.arange(num_steps) - t0) * DT
    xy = np.stack([x0 + speed * t, np.full(num_steps, y)], -1)
    states = ego_from_xy(xy)
    states[:, EgoIndex.VX] = speed
    states[:, EgoIndex.AX] = 0.0
    return states


def track(poses: np.ndarray, speed: np.ndarray) -> np.ndarray:
    """:param poses: [T, 3] box-centre poses. :param speed: [T] speed along the heading. :return: [T, AgentIndex.SIZE]."""
    poses = np.asarray(poses, dtype=np.float64)
    speed = np.broadcast_to(np.asarray(speed, dtype=np.float64), poses.shape[:1])
    out = np.zeros((len(poses), AgentIndex.SIZE))
    out[:, :3] = poses
    out[:, AgentIndex.VX] = speed * np.cos(poses[:, 2])
    out[:, AgentIndex.VY] = speed * np.sin(poses[:, 2])
    return out


def moving_track(x0: float, y: float, speed: float, heading: float = 0.0, num_steps: int = NUM_ITERATIONS, t0: int = 0) -> np.ndarray:
    """:param x0: centre x at step t0. :param y: centre y at step t0. :param speed: [m/s]. :param heading: [rad].
    :param num_steps: T. :param t0: reference step. :return: [T, AgentIndex.SIZE] constant-velocity track."""
    t = (np.arange(num_steps) - t0) * DT
    poses = np.stack([x0 + speed * np.cos(heading) * t, y + speed * np.sin(heading) * t, np.full(num_steps, heading)], -1)
    return track(poses, np.full(num_steps, speed))


def tracks(states: Sequence[np.ndarray], types: Sequence[int], sizes: Optional[Sequence[Sequence[float]]] = None) -> AgentTracks:
    """:param states: per agent [T, AgentIndex.SIZE]. :param types: AgentType values. :param sizes: (length, width) each,
    a 4.5 x 2 car when None. :return: tracks, all valid."""
    n = len(states)
    if n == 0:
        return AgentTracks.empty(NUM_ITERATIONS)
    st = np.stack(states)
    sz = np.asarray(sizes if sizes is not None else [[4.5, 2.0]] * n, dtype=np.float64)
    return AgentTracks(np.array([f"agent_{i}" for i in range(n)], dtype=object), np.asarray(types), sz, st, np.ones(st.shape[:2], bool))


def make_log(
    road_map: RoadMap,
    expert: np.ndarray,
    agents: Optional[AgentTracks] = None,
    scenario_id: str = "test/0",
    scenario_type: str = "test",
) -> ScenarioLog:
    """:param road_map: map. :param expert: [TOTAL_STEPS, EgoIndex.SIZE] expert states. :param agents: log tracks over
    TOTAL_STEPS (none when None). :param scenario_id: id. :param scenario_type: type. :return: the log (route rb0..rb2)."""
    if agents is None:
        agents = AgentTracks.empty(len(expert))
    lights = TrafficLights((), np.zeros((len(expert), 0), dtype=np.int64))
    return ScenarioLog(
        scenario_id=scenario_id,
        scenario_type=scenario_type,
        map=road_map,
        route_roadblock_ids=("rb0", "rb1", "rb2"),
        mission_goal=np.array([290.0, 0.0, 0.0]),
        ego=expert,
        agents=agents,
        traffic_lights=lights,
    )


def make_history(
    log: ScenarioLog,
    ego: np.ndarray,
    agents: Optional[AgentTracks] = None,
    challenge: Challenge = Challenge.CLOSED_LOOP_NONREACTIVE,
    trajectories: Optional[List[Trajectory]] = None,
) -> SimulationHistory:
    """A run over the log.

    :param log: scenario log.
    :param ego: [NUM_ITERATIONS, EgoIndex.SIZE] simulated ego.
    :param agents: simulated tracks over NUM_ITERATIONS (none when None).
    :param challenge: challenge.
    :param trajectories: planner outputs; the expert's 8 s future at every call when None.
    :return: the history.
    """
    if agents is None:
        agents = AgentTracks.empty(NUM_ITERATIONS)
    if trajectories is None:
        trajectories = expert_plans(log)
    return SimulationHistory(
        log=log,
        challenge=challenge,
        ego=ego,
        agents=agents,
        trajectories=trajectories,
        planner_name="test_planner",
        step_times_s=np.zeros(len(trajectories)),
    )


def expert_plans(log: ScenarioLog, offset: Optional[np.ndarray] = None) -> List[Trajectory]:
    """The expert's own future as the plan of every call, optionally displaced.

    :param log: the log.
    :param offset: [NUM_FUTURE_STEPS + 1, 2] displacement of each plan state (0 at the present).
    :return: NUM_ITERATIONS - 1 trajectories of 8 s.
    """
    plans = []
    for i in range(log.num_iterations - 1):
        k = log.step_index(i)
        states = log.ego[k : k + NUM_FUTURE_STEPS + 1].copy()
        if offset is not None:
            states[:, :2] += offset
        plans.append(Trajectory(states, start_time_s=i * log.dt))
    return plans


__all__ = [
    "DT",
    "NUM_ITERATIONS",
    "NUM_HISTORY_STEPS",
    "TOTAL_STEPS",
    "constant_speed_ego",
    "ego_from_xy",
    "junction_map",
    "left_turn_xy",
    "route_log",
    "expert_plans",
    "make_history",
    "make_log",
    "moving_track",
    "straight_map",
    "track",
    "tracks",
]
