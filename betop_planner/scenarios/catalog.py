"""The interactive scenario types: each builder turns a seeded generator into a map, actors with
personalities, light phases and the ego route; the driver then simulates them jointly.

Every builder places a *key* agent (or agents) timed so that it meets ego at a conflict within
the scenario's 15 s, with the timing offset and the personalities drawn from the seed, so that
who yields varies from seed to seed. The measured outcome is read from the simulation.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np

from betop_planner.common.state import NUM_FUTURE_STEPS, NUM_HISTORY_STEPS, NUM_ITERATIONS, AgentType, TrafficLightStatus
from betop_planner.common.vehicle import PACIFICA
from betop_planner.maps.map_model import RoadMap
from betop_planner.scenarios import maps as M
from betop_planner.scenarios.actors import ActorSpec, Maneuver, Personality, SimulationResult
from betop_planner.scenarios.paths import ActorPath, build_path

NUM_STEPS = NUM_HISTORY_STEPS + NUM_ITERATIONS + NUM_FUTURE_STEPS  # 250 steps of 0.1 s
EGO_ID = "ego"
CYCLIST_SIZE = (1.8, 0.7)
PEDESTRIAN_SIZE = (0.6, 0.6)
CONE_SIZE = 0.5
WALKING_SPEED = 1.4  # [m/s]
GREEN, YELLOW, RED = int(TrafficLightStatus.GREEN), int(TrafficLightStatus.YELLOW), int(TrafficLightStatus.RED)
YELLOW_STEPS = 30
ALL_RED_STEPS = 10
MIN_YIELD_STEPS = 5  # an actor held at least 0.5 s by another counts as having yielded to it


@dataclass(frozen=True)
class ScenarioSetup:
    """What a builder hands to the generator.

    :param map: road map.
    :param actors: ego first (id 'ego'), then the agents.
    :param route_roadblock_ids: ego's route in driving order.
    :param light_status: connector id -> [T] TrafficLightStatus values.
    :param key_agent_ids: the agents ego interacts with.
    :param parameters: drawn parameters, for the log's metadata.
    :param outcome: measures the interaction outcome from the simulation.
    :param passing_roadblock_ids: roadblocks ego may borrow (passing through the oncoming lane).
    """

    map: RoadMap
    actors: Tuple[ActorSpec, ...]
    route_roadblock_ids: Tuple[str, ...]
    light_status: Dict[str, np.ndarray]
    key_agent_ids: Tuple[str, ...]
    parameters: Dict[str, object]
    outcome: Callable[[SimulationResult, "ScenarioSetup"], str]
    passing_roadblock_ids: Tuple[str, ...] = ()


# ------------------------------------------------------------------------------------- helpers
def _route_of(road_map: RoadMap, lane_ids: Sequence[str]) -> Tuple[str, ...]:
    out: List[str] = []
    for lid in lane_ids:
        rb = road_map.lane(lid).roadblock_id
        if not out or out[-1] != rb:
            out.append(rb)
    return tuple(out)


def _ego(path: ActorPath, station: float, speed: float, rng: np.random.Generator, **kwargs) -> ActorSpec:
    """Ego expert: the Pacifica box, centre on the path (station of the box centre)."""
    low, high = kwargs.pop("assertiveness", (0.0, 1.0))
    return ActorSpec(
        id=EGO_ID,
        agent_type=AgentType.EGO,
        length=PACIFICA.length,
        width=PACIFICA.width,
        path=path,
        start_station=station,
        start_speed=speed,
        personality=Personality.sample(rng, low, high),
        **kwargs,
    )


def _vehicle(actor_id: str, path: ActorPath, station: float, speed: float, rng: np.random.Generator, **kwargs) -> ActorSpec:
    low, high = kwargs.pop("assertiveness", (0.0, 1.0))
    length = float(rng.uniform(4.3, 5.2))
    width = float(rng.uniform(1.8, 2.05))
    return ActorSpec(
        id=actor_id,
        agent_type=kwargs.pop("agent_type", AgentType.VEHICLE),
        length=length,
        width=width,
        path=path,
        start_station=station,
        start_speed=speed,
        personality=Personality.sample(rng, low, high),
        **kwargs,
    )


def _stream(
    prefix: str,
    path: ActorPath,
    rng: np.random.Generator,
    head_station: float,
    count: int,
    headway: Tuple[float, float],
    speed: float,
    spawn_after: int = 0,
) -> List[ActorSpec]:
    """Vehicles on one path: the first at ``head_station``, the others behind it at drawn time
    headways; those that would start before the path do so later, entering at its start."""
    out: List[ActorSpec] = []
    station = head_station
    for k in range(count):
        if k > 0:
            # time headway, never closer than a standing queue (box lengths plus a gap)
            station -= max(speed * float(rng.uniform(*headway)), 0.0) + out[-1].length + 2.5
        if station >= 0.0:
            out.append(_vehicle(f"{prefix}{k}", path, station, speed, rng, spawn_step=spawn_after))
        else:
            step = spawn_after + int(round(-station / max(speed, 2.0) / 0.1))
            if step >= NUM_STEPS - 10:
                break
            out.append(_vehicle(f"{prefix}{k}", path, 0.0, speed, rng, spawn_step=step))
    return out


def _two_phase_lights(road_map: RoadMap, phase_a_arms: Sequence[int], a_green_until: int, a_starts_green: bool) -> Dict[str, np.ndarray]:
    """Two-phase signal: phase A (arms ``phase_a_arms``) and phase B (the others) alternate with
    yellow and all-red in between. Phase A is green up to ``a_green_until`` when it starts green,
    else red until it turns green at ``a_green_until``.

    :return: connector id -> [T] status.
    """
    t = np.arange(NUM_STEPS)
    if a_starts_green:
        a = np.where(t < a_green_until, GREEN, np.where(t < a_green_until + YELLOW_STEPS, YELLOW, RED))
        b_start = a_green_until + YELLOW_STEPS + ALL_RED_STEPS
        b = np.where(t < b_start, RED, GREEN)
    else:
        b_end = a_green_until - YELLOW_STEPS - ALL_RED_STEPS
        b = np.where(t < b_end, GREEN, np.where(t < b_end + YELLOW_STEPS, YELLOW, RED))
        a = np.where(t < a_green_until, RED, GREEN)
    out = {}
    for lane in road_map.lanes.values():
        if lane.has_traffic_light:
            arm = int(lane.id.split("_")[1])
            out[lane.id] = (a if arm in phase_a_arms else b).astype(np.int64)
    return out


def _intersection_path(road_map: RoadMap, arm: int, movement: str, lane: int = 0) -> Tuple[ActorPath, Tuple[str, ...]]:
    n_exit = M.movement_exit_arm(arm, movement)
    n_lanes = len(road_map.roadblock(f"in_{arm}").lane_ids)
    # turns leave from the lane next to their side of the road
    lane = {"left": 0, "right": n_lanes - 1}.get(movement, lane)
    lanes = (M.inbound_lane_id(arm, lane), M.connector_lane_id(arm, movement, lane), M.outbound_lane_id(n_exit, lane))
    return build_path(road_map, lanes), lanes


def _ego_approaching_arm_1(
    road: RoadMap,
    movement: str,
    rng: np.random.Generator,
    speed_range: Tuple[float, float],
    distance_range: Tuple[float, float],
    box_front_at_distance: bool = True,
) -> Tuple[ActorSpec, ActorPath, Tuple[str, ...], float, float, float]:
    """The intersection builders' shared start: ego on arm 1 heading for the stop line.

    Draws the speed, then the distance to the stop line, from ``rng`` (in this order, as every
    builder's seeded outcome depends on it), then ego's personality.

    :param road: the intersection map.
    :param movement: ego's movement through the junction (straight / left / right).
    :param rng: the scenario's seeded generator.
    :param speed_range: [m/s] ego's start speed is drawn from it.
    :param distance_range: [m] ego's distance to the stop line is drawn from it.
    :param box_front_at_distance: the distance is to the box front (else to the box centre).
    :return: ego's spec, path, lanes, the stop line's station on the path, start speed, start station.
    """
    ego_path, ego_lanes = _intersection_path(road, 1, movement)
    stop_station = ego_path.lane_starts[1]
    ego_speed = float(rng.uniform(*speed_range))
    ego_station = stop_station - float(rng.uniform(*distance_range))
    if box_front_at_distance:
        ego_station = ego_station - PACIFICA.length / 2.0
    ego = _ego(ego_path, ego_station, ego_speed, rng)
    return ego, ego_path, ego_lanes, stop_station, ego_speed, ego_station


def _road_lanes(direction: str, index: int, segments: int) -> Tuple[str, ...]:
    return tuple(M.road_lane_id(direction, k, index) for k in range(segments))


def _straight_road_lane(cfg: M.StraightRoadConfig, lane: int) -> Tuple[RoadMap, Tuple[str, ...], ActorPath]:
    """The straight-road builders' shared start: the road and the path along one forward lane.

    :param cfg: the road.
    :param lane: forward lane index (0: leftmost).
    :return: the map, the lane ids over every segment, the path along them.
    """
    road = M.straight_road(cfg)
    lanes = _road_lanes("fwd", lane, cfg.num_segments)
    return road, lanes, build_path(road, lanes)


def _station_for_eta(path: ActorPath, target: float, speed: float, eta: float, length: float) -> float:
    """Station of a box centre whose front reaches ``target`` after ``eta`` s at ``speed``."""
    return float(np.clip(target - speed * eta - length / 2.0, 0.0, path.length - 1.0))


def _entry_order(result: SimulationResult, setup: ScenarioSetup, other: str) -> Optional[str]:
    """'ego_first' / 'agent_first' at the first conflict zone of ego and ``other`` (None without zone)."""
    lengths = [a.length for a in setup.actors]
    e, o = result.index(EGO_ID), result.index(other)
    steps = result.zone_entry_steps(e, o, lengths)
    if steps is None:
        return None
    return "ego_first" if steps[0] < steps[1] else "agent_first"


def _yield_outcome(result: SimulationResult, setup: ScenarioSetup) -> str:
    """Ego's relation to the key agents at the conflict: ego_yielded when any key agent got
    through the conflict zone first while ego was held by it, agent_yielded otherwise."""
    e = result.index(EGO_ID)
    keys = [result.index(k) for k in setup.key_agent_ids if k in result.ids]
    if not keys:
        return "no_interaction"
    ego_yield = any(result.yielded[e, k] >= MIN_YIELD_STEPS and _entry_order(result, setup, result.ids[k]) == "agent_first" for k in keys)
    if ego_yield:
        return "ego_yielded"
    agent_yield = any(result.yielded[k, e] >= MIN_YIELD_STEPS for k in keys)
    return "agent_yielded" if agent_yield else "ego_went_first"


def _ego_min_speed(result: SimulationResult, upto: Optional[int] = None) -> float:
    v = result.speeds[result.index(EGO_ID)]
    return float(v[NUM_HISTORY_STEPS:upto].min())


# ------------------------------------------------------------------------------------- builders
def unprotected_left_turn(rng: np.random.Generator) -> ScenarioSetup:
    """Ego turns left on green across an oncoming stream it must find a gap in.

    :param rng: the scenario's seeded generator.
    :return: the set-up.
    """
    lanes = int(rng.integers(1, 3))
    cfg = M.IntersectionConfig(lanes_per_direction=lanes, traffic_lights=True)
    road = M.intersection(cfg)
    ego, ego_path, ego_lanes, stop_station, ego_speed, ego_station = _ego_approaching_arm_1(road, "left", rng, (7.0, 10.0), (30.0, 50.0))
    # ego reaches the crossing point ~ (distance + 12 m) / speed from now
    t_ego = (stop_station - ego_station + 12.0) / ego_speed
    delta = float(rng.uniform(-3.0, 3.0))
    actors: List[ActorSpec] = [ego]
    key_ids: List[str] = []
    for lane in range(lanes):
        path, _ = _intersection_path(road, 3, "straight", lane)
        speed = float(rng.uniform(9.0, 12.0))
        head_eta = max(t_ego + delta + (2.0 if lane else 0.0), 1.0)
        head = _station_for_eta(path, path.lane_starts[1] + 8.0, speed, head_eta, 4.7)
        # the stream ahead of the key car (already through) and behind it
        ahead = [_vehicle(f"oncoming_{lane}_lead", path, min(head + speed * float(rng.uniform(2.5, 5.0)), path.length - 5.0), speed, rng)]
        stream = _stream(f"oncoming_{lane}_", path, rng, head, int(rng.integers(2, 5)), (2.0, 6.0), speed)
        actors += ahead + stream
        key_ids.append(stream[0].id)
    # cross traffic waiting at red, released after the ego phase
    for arm in (0, 2):
        path, _ = _intersection_path(road, arm, "straight")
        actors += _stream(f"cross_{arm}_", path, rng, path.lane_starts[1] - 8.0, 2, (1.5, 2.5), 0.0)
    green_until = int(rng.integers(170, 200))
    lights = _two_phase_lights(road, (1, 3), green_until, True)
    return ScenarioSetup(
        road,
        tuple(actors),
        _route_of(road, ego_lanes),
        lights,
        tuple(key_ids),
        {"lanes": lanes, "ego_speed": ego_speed, "timing_offset_s": delta, "green_until_step": green_until},
        _yield_outcome,
    )


def unsignalized_intersection(rng: np.random.Generator) -> ScenarioSetup:
    """Ego crosses an unsignalised intersection (all-way or two-way stop) against crossing traffic.

    :param rng: the scenario's seeded generator.
    :return: the set-up.
    """
    control = ["all_way_stop", "ego_minor", "ego_major"][int(rng.integers(0, 3))]
    stops = {"all_way_stop": (0, 1, 2, 3), "ego_minor": (1, 3), "ego_major": (0, 2)}[control]
    road = M.intersection(M.IntersectionConfig(stop_signs=stops))
    movement = ["straight", "straight", "left", "right"][int(rng.integers(0, 4))]
    ego, ego_path, ego_lanes, stop_station, ego_speed, ego_station = _ego_approaching_arm_1(road, movement, rng, (6.0, 10.0), (25.0, 45.0))
    t_ego = (stop_station - ego_station) / ego_speed + (2.5 if 1 in stops else 0.0)
    actors: List[ActorSpec] = [ego]
    key_ids: List[str] = []
    for arm in (0, 2):
        # the west arm's straight path meets every ego movement (crossing, or merging for a right turn)
        mv = "straight" if arm == 0 else ["straight", "left"][int(rng.integers(0, 2))]
        path, _ = _intersection_path(road, arm, mv)
        speed = float(rng.uniform(6.0, 10.0))
        delta = float(rng.uniform(-2.5, 2.5)) + (2.5 if arm in stops else 0.0)
        station = _station_for_eta(path, path.lane_starts[1], speed, max(t_ego + delta, 1.0), 4.7)
        stream = _stream(f"cross_{arm}_", path, rng, station, int(rng.integers(1, 3)), (3.0, 6.0), speed)
        actors += stream
        key_ids.append(stream[0].id)
    path, _ = _intersection_path(road, 3, "straight")
    actors += _stream("oncoming_", path, rng, float(rng.uniform(150.0, 250.0)), 1, (3.0, 5.0), 8.0)
    return ScenarioSetup(
        road,
        tuple(actors),
        _route_of(road, ego_lanes),
        {},
        tuple(key_ids),
        {"control": control, "ego_movement": movement, "ego_speed": ego_speed},
        _yield_outcome,
    )


def signalized_intersection(rng: np.random.Generator) -> ScenarioSetup:
    """Ego queues behind a lead vehicle at a red light, cross traffic passes, both go on green.

    :param rng: the scenario's seeded generator.
    :return: the set-up.
    """
    road = M.intersection(M.IntersectionConfig(traffic_lights=True, lanes_per_direction=int(rng.integers(1, 3))))
    movement = ["straight", "straight", "right"][int(rng.integers(0, 3))]
    ego, ego_path, ego_lanes, stop_station, ego_speed, ego_station = _ego_approaching_arm_1(
        road, movement, rng, (8.0, 12.0), (45.0, 80.0), box_front_at_distance=False
    )
    lead_path, _ = _intersection_path(road, 1, "straight")
    lead = _vehicle("lead", lead_path, ego_station + float(rng.uniform(12.0, 25.0)), ego_speed, rng)
    green_at = int(rng.integers(50, 130))
    lights = _two_phase_lights(road, (1, 3), green_at, False)
    actors: List[ActorSpec] = [ego, lead]
    for arm in (0, 2):
        path, _ = _intersection_path(road, arm, "straight")
        speed = float(rng.uniform(9.0, 12.0))
        actors += _stream(f"cross_{arm}_", path, rng, path.lane_starts[1] - float(rng.uniform(5.0, 40.0)), 3, (1.8, 4.0), speed)
    path, _ = _intersection_path(road, 3, "straight")
    actors += _stream("oncoming_", path, rng, path.lane_starts[1] - 15.0, 2, (2.0, 3.0), 0.0)

    def outcome(result: SimulationResult, setup: ScenarioSetup) -> str:
        e = result.index(EGO_ID)
        before = result.stations[e] + PACIFICA.length / 2.0 < stop_station
        stopped = (result.speeds[e] < 0.5) & before & result.valid[e]
        return "ego_stopped_at_red" if stopped.any() else "ego_passed_on_green"

    return ScenarioSetup(
        road,
        tuple(actors),
        _route_of(road, ego_lanes),
        lights,
        ("lead",),
        {"ego_movement": movement, "green_at_step": green_at, "ego_speed": ego_speed},
        outcome,
    )


def zipper_merge(rng: np.random.Generator) -> ScenarioSetup:
    """Ego merges from an on-ramp into a stream on the rightmost lane (or drives that lane while
    ramp vehicles merge in front of it).

    :param rng: the scenario's seeded generator.
    :return: the set-up.
    """
    cfg = M.OnRampConfig()
    road = M.on_ramp_merge(cfg)
    n = cfg.num_main_lanes
    right = (f"{M.MAIN_BEFORE}_{n - 1}", f"{M.MERGE_RB}_{n - 1}", f"{M.MAIN_AFTER}_{n - 1}")
    ramp = (f"{M.RAMP_RB}_0", f"{M.MERGE_RB}_ramp", f"{M.MAIN_AFTER}_{n - 1}")
    right_path, ramp_path = build_path(road, right), build_path(road, ramp)
    ego_on_ramp = bool(rng.uniform() < 0.6)
    speed = float(rng.uniform(8.0, 12.0))
    ego_path, ego_lanes, other_path = (ramp_path, ramp, right_path) if ego_on_ramp else (right_path, right, ramp_path)
    merge_station_ego = ego_path.lane_starts[1] + 20.0
    ego_station = merge_station_ego - float(rng.uniform(60.0, 90.0))
    ego = _ego(ego_path, ego_station, speed, rng)
    t_ego = (merge_station_ego - ego_station) / speed
    delta = float(rng.uniform(-2.0, 2.0))
    other_merge = other_path.lane_starts[1] + 20.0
    head = _station_for_eta(other_path, other_merge, speed, max(t_ego + delta, 1.0), 4.7)
    stream = _stream("merge_", other_path, rng, head, int(rng.integers(3, 6)), (1.2, 2.5), speed)
    lead = [_vehicle("ego_lane_lead", ego_path, ego_station + float(rng.uniform(20.0, 35.0)), speed, rng)]
    left = (f"{M.MAIN_BEFORE}_0", f"{M.MERGE_RB}_0", f"{M.MAIN_AFTER}_0")
    left_path = build_path(road, left)
    background = _stream("left_", left_path, rng, float(rng.uniform(80.0, 140.0)), 3, (2.0, 4.0), speed + 2.0)
    actors = [ego] + lead + stream + background
    key_ids = tuple(a.id for a in stream[:3])

    def outcome(result: SimulationResult, setup: ScenarioSetup) -> str:
        label = _yield_outcome(result, setup)
        return {"ego_yielded": "ego_merged_behind", "agent_yielded": "ego_merged_ahead", "ego_went_first": "ego_merged_ahead"}.get(label, label)

    return ScenarioSetup(
        road,
        tuple(actors),
        _route_of(road, ego_lanes),
        {},
        key_ids,
        {"ego_on_ramp": ego_on_ramp, "speed": speed, "timing_offset_s": delta},
        outcome,
    )


def cut_in(rng: np.random.Generator) -> ScenarioSetup:
    """A faster car in the left lane overtakes ego and cuts into ego's lane in front of it.

    :param rng: the scenario's seeded generator.
    :return: the set-up.
    """
    cfg = M.StraightRoadConfig(length=520.0, num_forward=2, num_backward=1, speed_limit=M.ARTERIAL_SPEED_LIMIT)
    road, ego_lanes, path = _straight_road_lane(cfg, 1)
    ego_speed = float(rng.uniform(9.0, 11.5))
    ego_station = float(rng.uniform(40.0, 70.0))
    ego = _ego(path, ego_station, ego_speed, rng, speed_schedule=((0, 0.85),))
    cutter = _vehicle(
        "cutter",
        path,
        ego_station - float(rng.uniform(0.0, 10.0)),
        ego_speed + float(rng.uniform(3.0, 5.0)),
        rng,
        assertiveness=(0.3, 1.0),
        start_offset=cfg.lane_width,
        maneuver=Maneuver("lane_change", 0.0, earliest_step=int(rng.integers(30, 60))),
    )
    lead = _vehicle("lead", path, ego_station + float(rng.uniform(70.0, 100.0)), ego_speed, rng, speed_schedule=((0, 0.85),))
    left_path = build_path(road, _road_lanes("fwd", 0, cfg.num_segments))
    background = _stream("left_", left_path, rng, ego_station - 40.0, 2, (2.5, 4.0), ego_speed + 2.0)
    oncoming = _stream("oncoming_", build_path(road, _road_lanes("bwd", 0, cfg.num_segments)), rng, 250.0, 3, (3.0, 8.0), 12.0)
    actors = [ego, cutter, lead] + background + oncoming

    def outcome(result: SimulationResult, setup: ScenarioSetup) -> str:
        e, c = result.index(EGO_ID), result.index("cutter")
        t0 = int(result.maneuver_step[c])
        if t0 < 0:
            return "no_cut_in"
        if result.stations[c, t0] < result.stations[e, t0]:
            return "cut_in_behind_ego"
        if result.cooperated[e, c] >= 10:
            return "ego_opened_gap_for_cut_in"
        acc = np.diff(result.speeds[e, t0:]) / 0.1
        return "ego_braked_for_cut_in" if acc.min() < -0.5 else "ego_kept_speed"

    return ScenarioSetup(
        road,
        tuple(actors),
        _route_of(road, ego_lanes),
        {},
        ("cutter",),
        {"ego_speed": ego_speed, "cutter_assertiveness": cutter.personality.assertiveness},
        outcome,
    )


def stop_and_go(rng: np.random.Generator) -> ScenarioSetup:
    """Ego follows a queue whose leader stops and goes repeatedly.

    :param rng: the scenario's seeded generator.
    :return: the set-up.
    """
    cfg = M.StraightRoadConfig(length=520.0, num_forward=1, num_backward=1)
    road, ego_lanes, path = _straight_road_lane(cfg, 0)
    speed = float(rng.uniform(6.0, 10.0))
    ego_station = float(rng.uniform(30.0, 60.0))
    ego = _ego(path, ego_station, speed, rng)
    schedule: List[Tuple[int, float]] = [(0, float(rng.uniform(0.5, 0.8)))]
    t = int(rng.integers(20, 50))
    while t < NUM_STEPS:
        schedule.append((t, 0.0))
        t += int(rng.integers(30, 70))
        schedule.append((t, float(rng.uniform(0.4, 0.8))))
        t += int(rng.integers(20, 50))
    num_between = int(rng.integers(0, 3))
    actors: List[ActorSpec] = [ego]
    station = ego_station
    for k in range(num_between + 1):
        station += float(rng.uniform(12.0, 22.0))
        leader = k == num_between
        actors.append(_vehicle(f"queue_{k}", path, station, speed, rng, speed_schedule=tuple(schedule) if leader else ()))
    oncoming = _stream("oncoming_", build_path(road, _road_lanes("bwd", 0, cfg.num_segments)), rng, 200.0, 4, (2.0, 6.0), 11.0)
    actors += oncoming

    def outcome(result: SimulationResult, setup: ScenarioSetup) -> str:
        v = result.speeds[result.index(EGO_ID), NUM_HISTORY_STEPS:]
        stopped = v < 0.3
        stops = int(np.sum(stopped[1:] & ~stopped[:-1]) + stopped[0])
        return f"ego_stopped_{stops}_times" if stops else "ego_slowed_without_stopping"

    return ScenarioSetup(
        road,
        tuple(actors),
        _route_of(road, ego_lanes),
        {},
        ("queue_0",),
        {"queue_length": num_between + 1, "leader_schedule": schedule},
        outcome,
    )


def pedestrian_crossing(rng: np.random.Generator) -> ScenarioSetup:
    """Pedestrians cross at a mid-block crosswalk ahead of ego.

    :param rng: the scenario's seeded generator.
    :return: the set-up.
    """
    x_c = float(rng.uniform(150.0, 200.0))
    cfg = M.StraightRoadConfig(length=520.0, num_forward=1, num_backward=1, crosswalk_x=x_c)
    road, ego_lanes, path = _straight_road_lane(cfg, 0)
    ego_speed = float(rng.uniform(9.0, 12.0))
    ego_station = float(rng.uniform(60.0, 100.0))
    ego = _ego(path, ego_station, ego_speed, rng)
    t_ego = (x_c - 2.0 - ego_station - PACIFICA.length / 2.0) / ego_speed
    half = cfg.lane_width
    actors: List[ActorSpec] = [ego]
    key_ids: List[str] = []
    for k in range(int(rng.integers(1, 4))):
        from_right = bool(rng.uniform() < 0.6)
        y0, y1 = (-half - 2.5, half + 3.0) if from_right else (half + 2.5, -half - 3.0)
        x = x_c - 1.3 + 1.3 * k  # side by side, each in its own strip of the crosswalk
        ped_path = build_path(None, polyline=np.array([[x, y0], [x, y1]]), speed_limit=WALKING_SPEED, key=f"ped_path_{k}", extension=2.0)
        walk = WALKING_SPEED * 0.95
        # reach ego's lane at ego's arrival +- a few seconds
        to_lane = 2.5 + (0.0 if from_right else half)
        depart = int(round((t_ego + float(rng.uniform(-6.0, 1.0)) - to_lane / walk) / 0.1))
        depart = int(np.clip(depart, 0, 120))
        actors.append(
            ActorSpec(
                id=f"pedestrian_{k}",
                agent_type=AgentType.PEDESTRIAN,
                length=PEDESTRIAN_SIZE[0],
                width=PEDESTRIAN_SIZE[1],
                path=ped_path,
                start_station=0.0,
                start_speed=0.0,
                personality=Personality.sample(rng),
                depart_step=depart,
            )
        )
        key_ids.append(f"pedestrian_{k}")
    oncoming_path = build_path(road, _road_lanes("bwd", 0, cfg.num_segments))
    oncoming = _stream("oncoming_", oncoming_path, rng, float(rng.uniform(200.0, 300.0)), 3, (3.0, 7.0), 11.0)
    actors += oncoming

    def outcome(result: SimulationResult, setup: ScenarioSetup) -> str:
        e = result.index(EGO_ID)
        peds = [result.index(k) for k in setup.key_agent_ids]
        if any(result.yielded[e, p] >= MIN_YIELD_STEPS and _entry_order(result, setup, result.ids[p]) == "agent_first" for p in peds):
            return "ego_yielded_to_pedestrian"
        if any(result.yielded[p, e] >= MIN_YIELD_STEPS for p in peds):
            return "pedestrian_waited"
        return "ego_passed_first"

    return ScenarioSetup(
        road,
        tuple(actors),
        _route_of(road, ego_lanes),
        {},
        tuple(key_ids),
        {"crosswalk_x": x_c, "ego_speed": ego_speed, "num_pedestrians": len(key_ids)},
        outcome,
    )


def cyclist_alongside(rng: np.random.Generator) -> ScenarioSetup:
    """A cyclist rides near the kerb of ego's lane; ego follows it or passes it through the left
    lane when the left lane's traffic leaves room.

    :param rng: the scenario's seeded generator.
    :return: the set-up.
    """
    cfg = M.StraightRoadConfig(length=520.0, num_forward=2, num_backward=1)
    road, ego_lanes, path = _straight_road_lane(cfg, 1)
    ego_speed = float(rng.uniform(8.0, 11.0))
    ego_station = float(rng.uniform(40.0, 70.0))
    ego = _ego(path, ego_station, ego_speed, rng, maneuver=Maneuver("pass", cfg.lane_width, obstacle_id="cyclist"))
    cyc_speed = float(rng.uniform(3.5, 6.0))
    cyclist = ActorSpec(
        id="cyclist",
        agent_type=AgentType.BICYCLE,
        length=CYCLIST_SIZE[0],
        width=CYCLIST_SIZE[1],
        path=path,
        start_station=ego_station + float(rng.uniform(25.0, 45.0)),
        start_speed=cyc_speed,
        personality=Personality.sample(rng),
        start_offset=-float(rng.uniform(0.8, 1.1)),
        speed_schedule=((0, cyc_speed / cfg.speed_limit),),
    )
    left_path = build_path(road, _road_lanes("fwd", 0, cfg.num_segments))
    background = _stream("left_", left_path, rng, ego_station + float(rng.uniform(0.0, 60.0)), int(rng.integers(2, 6)), (1.5, 5.0), ego_speed + 1.0)
    oncoming = _stream("oncoming_", build_path(road, _road_lanes("bwd", 0, cfg.num_segments)), rng, 250.0, 3, (3.0, 8.0), 12.0)
    actors = [ego, cyclist] + background + oncoming

    def outcome(result: SimulationResult, setup: ScenarioSetup) -> str:
        e = result.index(EGO_ID)
        if result.maneuver_step[e] < 0:
            return "ego_followed_cyclist"
        waited = result.speeds[e, : int(result.maneuver_step[e]) + 1].min() < 0.8 * ego_speed
        return "ego_waited_then_passed_cyclist" if waited else "ego_passed_cyclist"

    return ScenarioSetup(
        road,
        tuple(actors),
        _route_of(road, ego_lanes),
        {},
        ("cyclist",),
        {"ego_speed": ego_speed, "cyclist_speed": cyc_speed, "left_lane_vehicles": len(background)},
        outcome,
    )


def lane_change_dense_traffic(rng: np.random.Generator) -> ScenarioSetup:
    """Ego's lane ends; it must merge into a dense stream in the left lane, whose polite drivers
    may open a gap for it.

    :param rng: the scenario's seeded generator.
    :return: the set-up.
    """
    cfg = M.StraightRoadConfig(length=520.0, num_forward=2, num_backward=1, num_segments=4, drop_forward_lane_at_segment=2)
    road, ref_lanes, path = _straight_road_lane(cfg, 0)
    lane_end = cfg.length / cfg.num_segments * 2
    speed = float(rng.uniform(7.0, 11.0))
    ego_station = float(rng.uniform(70.0, 120.0))
    ego = _ego(
        path,
        ego_station,
        speed,
        rng,
        start_offset=-cfg.lane_width,
        maneuver=Maneuver("lane_change", 0.0, earliest_step=int(rng.integers(20, 40)), lane_end_station=lane_end),
    )
    headway = (1.0, 2.0) if rng.uniform() < 0.5 else (1.8, 3.5)
    stream = _stream("stream_", path, rng, ego_station + float(rng.uniform(10.0, 40.0)), int(rng.integers(6, 10)), headway, speed)
    oncoming = _stream("oncoming_", build_path(road, _road_lanes("bwd", 0, cfg.num_segments)), rng, 300.0, 3, (3.0, 8.0), 12.0)
    actors = [ego] + stream + oncoming
    key_ids = tuple(a.id for a in stream)

    def outcome(result: SimulationResult, setup: ScenarioSetup) -> str:
        e = result.index(EGO_ID)
        t0 = int(result.maneuver_step[e])
        if t0 < 0:
            return "ego_never_merged"
        # a follower that slowed for ego for at least 1 s and ended up behind it opened the gap
        helped = [j for j in range(len(result.ids)) if result.cooperated[j, e] >= 10 and result.stations[j, t0] < result.stations[e, t0]]
        stopped = result.speeds[e, : t0 + 1].min() < 0.5
        if helped:
            return "agent_opened_gap"
        return "ego_stopped_for_gap" if stopped else "ego_found_gap"

    return ScenarioSetup(
        road,
        tuple(actors),
        _route_of(road, ref_lanes),
        {},
        key_ids,
        {"speed": speed, "stream_size": len(stream), "lane_end_x": lane_end, "headway_range_s": headway},
        outcome,
    )


def parked_vehicle_pass(rng: np.random.Generator) -> ScenarioSetup:
    """A parked car blocks ego's lane; ego passes through the oncoming lane when the oncoming
    stream leaves a gap.

    :param rng: the scenario's seeded generator.
    :return: the set-up.
    """
    cfg = M.StraightRoadConfig(length=520.0, num_forward=1, num_backward=1)
    road, ego_lanes, path = _straight_road_lane(cfg, 0)
    ego_speed = float(rng.uniform(7.0, 10.0))
    ego_station = float(rng.uniform(50.0, 80.0))
    parked_station = ego_station + float(rng.uniform(45.0, 70.0))
    ego = _ego(path, ego_station, ego_speed, rng, maneuver=Maneuver("pass", cfg.lane_width, obstacle_id="parked"))
    parked = _vehicle("parked", path, parked_station, 0.0, rng, is_static=True, start_offset=-float(rng.uniform(0.2, 0.5)))
    # a warning cone just off the lane edge behind the parked car: a static object for the scene
    cone = ActorSpec(
        id="cone",
        agent_type=AgentType.STATIC,
        length=CONE_SIZE,
        width=CONE_SIZE,
        path=path,
        start_station=parked_station - parked.length / 2.0 - 2.0,
        start_speed=0.0,
        personality=Personality.from_assertiveness(0.5),
        start_offset=-(cfg.lane_width / 2.0 + 0.4),
        is_static=True,
    )
    on_path = build_path(road, _road_lanes("bwd", 0, cfg.num_segments))
    # oncoming cars meet ego around the parked car at drawn offsets
    t_ego = (parked_station - ego_station) / ego_speed
    on_speed = float(rng.uniform(9.0, 12.0))
    meet = cfg.length - parked_station
    # most streams meet ego at the parked car; some come late enough for ego to pass first
    offset = float(rng.uniform(4.0, 8.0)) if rng.uniform() < 0.35 else float(rng.uniform(-3.0, 2.0))
    head = _station_for_eta(on_path, meet, on_speed, max(t_ego + offset, 1.0), 4.7)
    oncoming = _stream("oncoming_", on_path, rng, head, int(rng.integers(2, 6)), (1.5, 5.0), on_speed)
    actors = [ego, parked, cone] + oncoming
    key_ids = tuple(a.id for a in oncoming)

    def outcome(result: SimulationResult, setup: ScenarioSetup) -> str:
        e = result.index(EGO_ID)
        t0 = int(result.maneuver_step[e])
        if t0 < 0:
            return "ego_stuck_behind_parked"
        return "ego_waited_for_oncoming" if result.speeds[e, : t0 + 1].min() < 1.0 else "ego_passed_without_stopping"

    return ScenarioSetup(
        road,
        tuple(actors),
        _route_of(road, ego_lanes),
        {},
        key_ids,
        {"ego_speed": ego_speed, "parked_x": parked_station, "oncoming_speed": on_speed, "oncoming_offset_s": offset},
        outcome,
        passing_roadblock_ids=tuple(M.road_roadblock_id("bwd", k) for k in range(cfg.num_segments)),
    )


def t_junction_left_turn(rng: np.random.Generator) -> ScenarioSetup:
    """Ego leaves a stop-controlled minor road of a T-junction turning left across both major directions.

    :param rng: the scenario's seeded generator.
    :return: the set-up.
    """
    road = M.intersection(M.IntersectionConfig(arms=(0, 1, 2), stop_signs=(1,)))
    ego, ego_path, ego_lanes, stop_station, ego_speed, ego_station = _ego_approaching_arm_1(road, "left", rng, (5.0, 9.0), (20.0, 40.0))
    t_ego = (stop_station - ego_station) / ego_speed + 3.0
    actors: List[ActorSpec] = [ego]
    key_ids: List[str] = []
    # major-road traffic from both sides or from one; its first car arrives around ego's turn
    arms = [(0, 2), (0,), (2,)][int(rng.integers(0, 3))]
    for arm in arms:
        path, _ = _intersection_path(road, arm, "straight")
        speed = float(rng.uniform(9.0, 12.0))
        station = _station_for_eta(path, path.lane_starts[1], speed, max(t_ego + float(rng.uniform(-2.0, 12.0)), 1.0), 4.7)
        stream = _stream(f"major_{arm}_", path, rng, station, int(rng.integers(1, 4)), (2.5, 7.0), speed)
        actors += stream
        key_ids.append(stream[0].id)
    return ScenarioSetup(
        road,
        tuple(actors),
        _route_of(road, ego_lanes),
        {},
        tuple(key_ids),
        {"ego_speed": ego_speed, "major_arms": list(arms)},
        _yield_outcome,
    )


SCENARIO_BUILDERS: Dict[str, Callable[[np.random.Generator], ScenarioSetup]] = {
    "unprotected_left_turn": unprotected_left_turn,
    "unsignalized_intersection": unsignalized_intersection,
    "signalized_intersection": signalized_intersection,
    "zipper_merge": zipper_merge,
    "cut_in": cut_in,
    "stop_and_go": stop_and_go,
    "pedestrian_crossing": pedestrian_crossing,
    "cyclist_alongside": cyclist_alongside,
    "lane_change_dense_traffic": lane_change_dense_traffic,
    "parked_vehicle_pass": parked_vehicle_pass,
    "t_junction_left_turn": t_junction_left_turn,
}
SCENARIO_TYPES: Tuple[str, ...] = tuple(SCENARIO_BUILDERS)
