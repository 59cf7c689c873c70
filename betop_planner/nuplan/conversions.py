"""nuPlan objects <-> core arrays: ego states, tracked objects, traffic lights, trajectories.

Conventions (both sides agree, so the conversions are exact up to float rounding):

- ego: rear-axle pose, body-frame rear-axle velocity / acceleration, tyre steering angle and rate;
- agents: box centre pose, world-frame velocity, (length, width), keyed by nuPlan's track token
  (a core id is served as a fixed-length hex token, :func:`served_token`, read back by :func:`core_id`);
- time: a log index ``k`` sits at ``k * DT`` seconds, ``TimePoint(k * 100_000)`` microseconds.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from typing import Dict, Iterable, List, Optional, Sequence, Tuple, Type

import numpy as np
from nuplan.common.actor_state.agent import Agent
from nuplan.common.actor_state.ego_state import EgoState
from nuplan.common.actor_state.oriented_box import OrientedBox
from nuplan.common.actor_state.scene_object import SceneObjectMetadata
from nuplan.common.actor_state.state_representation import StateSE2, StateVector2D, TimePoint
from nuplan.common.actor_state.static_object import StaticObject
from nuplan.common.actor_state.tracked_objects import TrackedObjects
from nuplan.common.actor_state.tracked_objects_types import TrackedObjectType
from nuplan.common.actor_state.vehicle_parameters import VehicleParameters, get_pacifica_parameters
from nuplan.common.maps.maps_datatypes import TrafficLightStatusData, TrafficLightStatusType
from nuplan.planning.simulation.observation.observation_type import DetectionsTracks
from nuplan.planning.simulation.trajectory.interpolated_trajectory import InterpolatedTrajectory

from betop_planner.common.state import DT, AgentIndex, AgentType, EgoIndex, TrafficLightStatus
from betop_planner.maps.map_model import RoadMap
from betop_planner.planners.interface import Trajectory
from betop_planner.scene import AgentTracks, Scene

US_PER_S = 1_000_000
STEP_US = int(round(DT * US_PER_S))
DEFAULT_BOX_HEIGHT = 1.5  # [m] agent box height (not in the core; nothing in the simulation path reads it)

#: core agent type -> nuPlan tracked object type (static obstacles become generic static objects)
CORE_TO_NUPLAN_TYPE: Dict[int, TrackedObjectType] = {
    int(AgentType.VEHICLE): TrackedObjectType.VEHICLE,
    int(AgentType.PEDESTRIAN): TrackedObjectType.PEDESTRIAN,
    int(AgentType.BICYCLE): TrackedObjectType.BICYCLE,
    int(AgentType.STATIC): TrackedObjectType.GENERIC_OBJECT,
}
#: nuPlan tracked object type -> core agent type (every static kind collapses to STATIC)
NUPLAN_TO_CORE_TYPE: Dict[TrackedObjectType, int] = {
    TrackedObjectType.VEHICLE: int(AgentType.VEHICLE),
    TrackedObjectType.PEDESTRIAN: int(AgentType.PEDESTRIAN),
    TrackedObjectType.BICYCLE: int(AgentType.BICYCLE),
    TrackedObjectType.TRAFFIC_CONE: int(AgentType.STATIC),
    TrackedObjectType.BARRIER: int(AgentType.STATIC),
    TrackedObjectType.CZONE_SIGN: int(AgentType.STATIC),
    TrackedObjectType.GENERIC_OBJECT: int(AgentType.STATIC),
}
_DYNAMIC_TYPES = {TrackedObjectType.VEHICLE, TrackedObjectType.PEDESTRIAN, TrackedObjectType.BICYCLE}
#: [bytes] a served track token holds the id's UTF-8 bytes, NUL-padded to this many, as hex
TOKEN_BYTES = 32


def served_token(track_id: str) -> str:
    """A core track id as the track token the devkit is served.

    nuPlan's IDM agents read meaning into token text: ``IDMAgentManager`` takes a leader whose
    token contains "ego" for ego and one containing "stop_line" for a stop line, and its occupancy
    map leaves out of an agent's nearest-obstacle search every token that is a substring of the
    agent's. Real tokens are hex strings of one length, so none of that fires there; a synthetic
    id such as ``ego_lane_lead`` or ``merge_1`` (in ``merge_10``) would. Hex digits never spell
    those words, and at one length no token is a substring of another.

    :param track_id: the core id (at most :data:`TOKEN_BYTES` bytes of UTF-8).
    :return: ``2 * TOKEN_BYTES`` hex digits; the id's bytes order the tokens as they order the ids.
    """
    raw = str(track_id).encode("utf-8")
    if len(raw) > TOKEN_BYTES:
        raise ConversionError(f"track id '{track_id}' is longer than {TOKEN_BYTES} bytes; it cannot be served as a token")
    return raw.ljust(TOKEN_BYTES, b"\0").hex()


def core_id(token: str) -> str:
    """:param token: a track token. :return: the core id it serves (:func:`served_token`), or the
    token itself when it is not one of ours (the devkit's own 16-digit tokens)."""
    if len(token) != 2 * TOKEN_BYTES:
        return token
    try:
        return bytes.fromhex(token).rstrip(b"\0").decode("utf-8")
    except ValueError:
        return token


class ConversionError(ValueError):
    """A nuPlan object cannot be expressed in the core's types (or the reverse)."""


def check_history_lengths(
    ego_states: Sequence[EgoState], observations: Sequence[DetectionsTracks], error: Type[ValueError] = ConversionError
) -> None:
    """:param ego_states: ego history. :param observations: one DetectionsTracks per ego state.
    :param error: the exception type to raise (a caller with its own error type, e.g. the feature
        builder's, names it here instead of translating every ConversionError).
    :raises error: they differ in number."""
    if len(ego_states) != len(observations):
        raise error(f"{len(ego_states)} ego states but {len(observations)} observations in the history")


def time_point_of_index(k: int) -> TimePoint:
    """:param k: log index. :return: its nuPlan time point."""
    return TimePoint(int(k) * STEP_US)


# ----------------------------------------------------------------------------------------- ego
def _ego_row(ego: EgoState) -> List[float]:
    """:param ego: nuPlan ego state. :return: its core ego row as a list (EgoIndex order)."""
    pose = ego.rear_axle
    dyn = ego.dynamic_car_state
    vel, acc = dyn.rear_axle_velocity_2d, dyn.rear_axle_acceleration_2d
    row = [0.0] * int(EgoIndex.SIZE)
    row[EgoIndex.X], row[EgoIndex.Y], row[EgoIndex.HEADING] = pose.x, pose.y, pose.heading
    row[EgoIndex.VX], row[EgoIndex.VY] = vel.x, vel.y
    row[EgoIndex.AX], row[EgoIndex.AY] = acc.x, acc.y
    row[EgoIndex.STEERING] = ego.tire_steering_angle
    row[EgoIndex.STEERING_RATE] = dyn.tire_steering_rate
    return row


def ego_state_to_array(ego: EgoState) -> np.ndarray:
    """:param ego: nuPlan ego state. :return: [EgoIndex.SIZE] core ego row."""
    return np.array(_ego_row(ego), dtype=np.float64)


def ego_states_to_array(egos: Iterable[EgoState]) -> np.ndarray:
    """:param egos: ego states, oldest first. :return: [T, EgoIndex.SIZE]."""
    rows = [_ego_row(e) for e in egos]
    if not rows:
        raise ConversionError("no ego states to convert")
    return np.array(rows, dtype=np.float64)


def yaw_rate_of_row(row: Sequence[float], vehicle: VehicleParameters) -> float:
    """The kinematic-bicycle yaw rate of a core ego row, ``vx * tan(steering) / wheel_base``: what
    nuPlan's ``KinematicBicycleModel`` gives every state it propagates and what the core's metrics
    (``metrics/samples.py``) assume.

    :param row: core ego row (EgoIndex order).
    :param vehicle: geometry (wheel base).
    :return: [rad/s] yaw rate.
    """
    return float(row[EgoIndex.VX]) * math.tan(float(row[EgoIndex.STEERING])) / vehicle.wheel_base


def ego_array_to_state(
    row: np.ndarray,
    time_point: TimePoint,
    vehicle: Optional[VehicleParameters] = None,
    previous_row: Optional[np.ndarray] = None,
    dt: float = DT,
) -> EgoState:
    """A core ego row as a nuPlan ego state whose yaw rate matches its steering angle.

    A state built with yaw rate 0 while the wheels are turned makes nuPlan's bicycle model jump to
    the steering's yaw rate in one step: a yaw-acceleration spike at step 1 that the comfort
    metric (through the centre acceleration) reads as a jerk no real ride had.

    :param row: [EgoIndex.SIZE] core ego row.
    :param time_point: its time.
    :param vehicle: geometry (Pacifica).
    :param previous_row: the row ``dt`` earlier, for the yaw acceleration (a backward difference,
        as the bicycle model computes it); None gives yaw acceleration 0.
    :param dt: [s] time between ``previous_row`` and ``row``.
    :return: nuPlan ego state at the rear axle.
    """
    vehicle = vehicle or get_pacifica_parameters()
    checked = _checked_row(row)
    yaw_accel = 0.0
    if previous_row is not None:
        yaw_accel = (yaw_rate_of_row(checked, vehicle) - yaw_rate_of_row(_checked_row(previous_row), vehicle)) / dt
    return _ego_state(checked, time_point, vehicle, yaw_accel)


def _checked_row(row: np.ndarray) -> List[float]:
    """:param row: a core ego row. :return: it as Python floats; ConversionError when not finite [EgoIndex.SIZE]."""
    row = np.asarray(row, dtype=np.float64)
    if row.shape != (int(EgoIndex.SIZE),) or not np.isfinite(row).all():
        raise ConversionError(f"ego row must be finite [{int(EgoIndex.SIZE)}], got shape {row.shape}")
    return row.tolist()


def _ego_state(row: List[float], time_point: TimePoint, vehicle: VehicleParameters, yaw_accel: float = 0.0) -> EgoState:
    """:param row: a checked core ego row as Python floats. :param time_point: its time.
    :param vehicle: geometry. :param yaw_accel: [rad/s^2] yaw acceleration.
    :return: nuPlan ego state at the rear axle, yaw rate from the steering angle."""
    return EgoState.build_from_rear_axle(
        rear_axle_pose=StateSE2(row[EgoIndex.X], row[EgoIndex.Y], row[EgoIndex.HEADING]),
        rear_axle_velocity_2d=StateVector2D(row[EgoIndex.VX], row[EgoIndex.VY]),
        rear_axle_acceleration_2d=StateVector2D(row[EgoIndex.AX], row[EgoIndex.AY]),
        tire_steering_angle=row[EgoIndex.STEERING],
        time_point=time_point,
        vehicle_parameters=vehicle,
        is_in_auto_mode=True,
        angular_vel=yaw_rate_of_row(row, vehicle),
        angular_accel=yaw_accel,
        tire_steering_rate=row[EgoIndex.STEERING_RATE],
    )


# ------------------------------------------------------------------------------------ agents
def tracks_to_tracked_objects(tracks: AgentTracks, step: int, time_point: TimePoint) -> TrackedObjects:
    """Agents valid at one step of core tracks as nuPlan tracked objects.

    :param tracks: core tracks.
    :param step: time index into the tracks.
    :param time_point: the step's time (metadata timestamp).
    :return: tracked objects (Agents for dynamic types, StaticObjects otherwise).
    """
    objects = []
    for n in np.nonzero(tracks.valid[:, step])[0]:
        s = tracks.states[n, step]
        obj_type = CORE_TO_NUPLAN_TYPE[int(tracks.types[n])]
        box = OrientedBox(
            StateSE2(s[AgentIndex.X], s[AgentIndex.Y], s[AgentIndex.HEADING]),
            float(tracks.sizes[n, 0]),
            float(tracks.sizes[n, 1]),
            DEFAULT_BOX_HEIGHT,
        )
        token = served_token(str(tracks.ids[n]))
        meta = SceneObjectMetadata(time_point.time_us, token=f"{token}@{step}", track_id=int(n), track_token=token)
        if obj_type in _DYNAMIC_TYPES:
            objects.append(Agent(obj_type, box, StateVector2D(s[AgentIndex.VX], s[AgentIndex.VY]), meta))
        else:
            objects.append(StaticObject(obj_type, box, meta))
    return TrackedObjects(objects)


#: one kept object of a frame: token, core type, length, width, x, y, heading, vx, vy
FrameRow = Tuple[str, int, float, float, float, float, float, float, float]


def _frame_rows(obs: DetectionsTracks, t: int) -> List[FrameRow]:
    """:param obs: one step's detections. :param t: its position in the history (for errors).
    :return: its agents (ego and unknown types dropped) as plain rows."""
    if not isinstance(obs, DetectionsTracks):
        raise ConversionError(f"observation {t} is {type(obs).__name__}, expected DetectionsTracks")
    rows = []
    for obj in obs.tracked_objects.tracked_objects:
        core_type = NUPLAN_TO_CORE_TYPE.get(obj.tracked_object_type)
        if core_type is None:
            continue  # ego and unknown types are not agents
        box, c = obj.box, obj.center
        vel = obj.velocity if isinstance(obj, Agent) else None
        rows.append(
            (
                core_id(obj.track_token),
                core_type,
                box.length,
                box.width,
                c.x,
                c.y,
                c.heading,
                vel.x if vel is not None else 0.0,
                vel.y if vel is not None else 0.0,
            )
        )
    return rows


class FrameCache:
    """Converted rows of recent observation frames: a planner's history buffer shifts by one frame
    per step, so each frame is converted once instead of once per step it stays in the buffer.

    Frames are matched by identity (the cache holds them, so an id is never reused while cached).

    :param capacity: frames kept (oldest evicted first).
    """

    def __init__(self, capacity: int = 64) -> None:
        self._capacity = capacity
        self._frames: "OrderedDict[int, Tuple[DetectionsTracks, List[FrameRow]]]" = OrderedDict()

    def rows(self, obs: DetectionsTracks, t: int) -> List[FrameRow]:
        """:param obs: one step's detections. :param t: its position in the history.
        :return: its rows (see :func:`observations_to_tracks`)."""
        hit = self._frames.get(id(obs))
        if hit is not None and hit[0] is obs:
            return hit[1]
        rows = _frame_rows(obs, t)
        self._frames[id(obs)] = (obs, rows)
        if len(self._frames) > self._capacity:
            self._frames.popitem(last=False)
        return rows


def observations_to_tracks(observations: Sequence[DetectionsTracks], cache: Optional[FrameCache] = None) -> AgentTracks:
    """Tracks over a history buffer, keyed by track token, in order of first appearance.

    :param observations: one DetectionsTracks per step, oldest first.
    :param cache: converted frames to reuse (a planner's, across its steps), or None.
    :return: tracks over len(observations) steps; an agent's size is its latest box.
    """
    num_steps = len(observations)
    index: Dict[str, int] = {}
    types: List[int] = []
    sizes: List[List[float]] = []
    entries: List[tuple] = []
    for t, obs in enumerate(observations):
        rows = cache.rows(obs, t) if cache is not None else _frame_rows(obs, t)
        for token, core_type, length, width, x, y, heading, vx, vy in rows:
            n = index.get(token)
            if n is None:
                n = index[token] = len(index)
                types.append(core_type)
                sizes.append([0.0, 0.0])
            sizes[n] = [length, width]
            entries.append((n, t, x, y, heading, vx, vy))
    if not index:
        return AgentTracks.empty(num_steps)
    states = np.zeros((len(index), num_steps, int(AgentIndex.SIZE)))  # [N, T, 5]
    valid = np.zeros((len(index), num_steps), dtype=bool)
    e = np.asarray(entries, dtype=np.float64)
    ni, ti = e[:, 0].astype(int), e[:, 1].astype(int)
    states[ni, ti] = e[:, 2:]
    valid[ni, ti] = True
    vel_bad = ~np.isfinite(states[..., AgentIndex.VX :]).all(-1)
    states[..., AgentIndex.VX :][vel_bad] = 0.0  # nuPlan marks unknown velocities with NaN
    return AgentTracks(np.array(list(index), dtype=object), np.array(types), np.array(sizes), states, valid)


# ------------------------------------------------------------------------------ traffic lights
def traffic_lights_to_dict(data: Iterable[TrafficLightStatusData]) -> Dict[str, TrafficLightStatus]:
    """:param data: nuPlan traffic light records. :return: lane connector id (str) -> core status."""
    return {str(d.lane_connector_id): TrafficLightStatus(int(d.status.value)) for d in data}


def traffic_lights_from_dict(lights: Dict[str, TrafficLightStatus], fid_of: Dict[str, str], time_point: TimePoint) -> List[TrafficLightStatusData]:
    """:param lights: core lane connector id -> status. :param fid_of: core id -> nuPlan fid.
    :param time_point: timestamp. :return: nuPlan traffic light records."""
    out = []
    for lid, status in lights.items():
        if lid not in fid_of:
            raise ConversionError(f"traffic light on unknown lane connector '{lid}'")
        out.append(TrafficLightStatusData(TrafficLightStatusType(int(status)), int(fid_of[lid]), time_point.time_us))
    return out


# -------------------------------------------------------------------------------- trajectories
def scene_from_nuplan(
    ego_states: Sequence[EgoState],
    observations: Sequence[DetectionsTracks],
    traffic_light_data: Iterable[TrafficLightStatusData],
    route_roadblock_ids: Sequence[str],
    mission_goal: Optional[StateSE2],
    road_map: RoadMap,
    scenario_id: str,
    iteration: int,
    time_s: float,
    frame_cache: Optional[FrameCache] = None,
) -> Scene:
    """A core scene from nuPlan objects: the one conversion planners, feature builders and scenario
    sources share (a planner input goes through :func:`betop_planner.nuplan.plugin.planner_input.scene_from_planner_input`).

    :param ego_states: ego history, oldest first, last = present.
    :param observations: one DetectionsTracks per ego state.
    :param traffic_light_data: lights at present.
    :param route_roadblock_ids: route (map object ids).
    :param mission_goal: goal pose; ego's present pose when None.
    :param road_map: the core map of the region around ego.
    :param scenario_id: id recorded in the scene.
    :param iteration: nuPlan iteration index.
    :param time_s: [s] time since iteration 0.
    :param frame_cache: converted observation frames to reuse across calls (see :class:`FrameCache`).
    :return: the scene.
    :raises ConversionError: the history's ego states and observations differ in number.
    """
    check_history_lengths(ego_states, observations)
    ego = ego_states_to_array(ego_states)  # [H+1, EgoIndex.SIZE]
    goal = ego[-1, :3].copy() if mission_goal is None else np.array([mission_goal.x, mission_goal.y, mission_goal.heading])
    return Scene(
        scenario_id=str(scenario_id),
        iteration=int(iteration),
        time_s=float(time_s),
        map=road_map,
        route_roadblock_ids=tuple(str(r) for r in route_roadblock_ids),
        mission_goal=goal,
        ego_history=ego,
        agents=observations_to_tracks(list(observations), frame_cache),
        traffic_lights=traffic_lights_to_dict(traffic_light_data),
    )


def trajectory_to_interpolated(
    trajectory: Trajectory, start_time_point: TimePoint, vehicle: Optional[VehicleParameters] = None
) -> InterpolatedTrajectory:
    """A core trajectory as nuPlan's InterpolatedTrajectory (states[0] at ``start_time_point``).

    :param trajectory: core trajectory, validated.
    :param start_time_point: time of states[0] (the current ego state's).
    :param vehicle: geometry.
    :return: the trajectory.
    """
    trajectory.validate(min_horizon_s=0.0)  # shape and finiteness, for the whole array at once
    rows = np.asarray(trajectory.states, dtype=np.float64)
    # read as Python floats, the vehicle built once: a planner step builds 81 states
    step_us = int(round(trajectory.dt * US_PER_S))
    vehicle = vehicle or get_pacifica_parameters()
    start_us = start_time_point.time_us
    plain = rows.tolist()
    rates = [yaw_rate_of_row(r, vehicle) for r in plain]
    accels = [0.0] + [(b - a) / trajectory.dt for a, b in zip(rates[:-1], rates[1:])]
    return InterpolatedTrajectory([_ego_state(row, TimePoint(start_us + j * step_us), vehicle, accels[j]) for j, row in enumerate(plain)])
