"""nuPlan-style IDM agents (reactive), the simulator's policy for the CLS-R challenge.

Reactive agents follow nuPlan's ``IDMAgents`` observation (``idm_agents_observation.yaml``,
``IDMAgentManager``, ``IDMAgent``), rule for rule:

- Only vehicles observed at iteration 0 become IDM agents. A vehicle first seen later never
  appears (nuPlan builds its agents from ``initial_tracked_objects`` only). A vehicle whose centre
  is on no lane / lane connector, or whose box snapped onto the lane's centreline overlaps ego, an
  open-loop object or an earlier agent, is dropped for the whole run, as nuPlan drops it.
- The lane graph is the bridged one nuPlan is served (:func:`~betop_planner.maps.bridges.bridged_map`:
  a lane -> lane link runs through a 5 m bridge connector), so routes and path ends are nuPlan's.
- Each agent rides a rail (:class:`~betop_planner.sim.lane_rails.Rail`, nuPlan's ``InterpolatedPath``):
  the lane's own centreline points with headings interpolated between them. Its path is extended
  over lane successors whenever less than ``minimum_path_length + target_velocity * headway_time``
  lies ahead: the successor with the least curvature at its start (nuPlan's three-point estimate)
  wins; a connector with a traffic light is entered only on GREEN, one without only when not RED.
  The target speed is the end lane's speed limit, read when the agent moves (so an extension
  over several lanes in one step tests the limit the agent had before it).
- The agents move one after another in log order. Each one's leader is the obstacle nearest
  (polygon distance) to its own occupancy footprint among those intersecting its path-to-go
  corridor (half-width = agent width / 2): ego, the other IDM agents (their projected footprints:
  box + ``v * headway_time`` ahead; those earlier in the order already moved this step, with their
  new speed), the open-loop objects of the next iteration (speed 0) and the stop lines of RED
  connectors on the agent's route (speed 0). With no leader, the end of the path is the leader
  (speed 0, gap = path left - length / 2).
- IDM parameters are nuPlan's (target 10 m/s unless the lane has a speed limit, min gap 1 m,
  headway 1.5 s, accel 1 m/s^2, decel 2 m/s^2); agents farther than 100 m from ego are removed.

Open-loop objects replay the log, including those that appear later. By default they are the
pedestrians, bicycles and static objects. nuPlan's config lists PEDESTRIAN and the static kinds
but not BICYCLE, so in nuPlan bicycles vanish from the reactive challenge; here they replay the
log (the project's choice: a cyclist on the road is real). ``open_loop_types=NUPLAN_OPEN_LOOP_TYPES``
gives nuPlan's rule.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, fields
from typing import Deque, Dict, List, Optional, Tuple

import numpy as np
import shapely
from shapely.geometry import LineString, Polygon

from betop_planner.common.idm import idm_acceleration, idm_step
from betop_planner.common.state import AgentIndex, AgentType, EgoIndex, TrafficLightStatus
from betop_planner.common.vehicle import PACIFICA, VehicleParameters, rear_axle_to_center
from betop_planner.maps.bridges import bridged_map
from betop_planner.maps.map_model import Lane, RoadMap
from betop_planner.scene import ScenarioLog
from betop_planner.sim.agents import AgentPolicy, AgentPolicyError, ego_footprint
from betop_planner.sim.lane_rails import (
    Rail,
    baseline_curvature_at_start,
    baseline_poses,
    box_polygons,
    path_to_go,
    rail_from_poses,
    rail_piece,
    snapped_pose,
    starting_lane,
)

#: agent types that replay the log in the reactive challenge (everything that is not a vehicle)
OPEN_LOOP_TYPES: Tuple[int, ...] = (int(AgentType.PEDESTRIAN), int(AgentType.BICYCLE), int(AgentType.STATIC))
#: nuPlan's ``open_loop_detections_types``: no BICYCLE, so cyclists vanish from its reactive challenge
NUPLAN_OPEN_LOOP_TYPES: Tuple[int, ...] = (int(AgentType.PEDESTRIAN), int(AgentType.STATIC))
#: bump when a change to the reactive agents changes CLS-R results, so stored CLS-R rows are
#: recomputed (the runner hashes it into CLS-R folders only; "2": nuPlan's rules step for step, 0.13.0)
IDM_AGENTS_VERSION = "2"
#: fields added after results folders were stored: left out of the repr at their defaults, so the
#: simulator's repr (in every folder's config hash) stays that of the release before for the other challenges
_LATER_FIELDS: Dict[str, object] = {"nuplan_starting_segment": False}


@dataclass(frozen=True, repr=False)
class IDMAgentsConfig:
    """Parameters of the reactive agents (nuPlan's ``idm_agents_observation.yaml``).

    :param target_velocity: [m/s] desired speed where the lane has no speed limit.
    :param min_gap_to_lead_agent: [m] IDM minimum gap.
    :param headway_time: [s] IDM time headway; also how far ahead an agent's footprint is projected.
    :param accel_max: [m/s^2] maximum acceleration.
    :param decel_max: [m/s^2] maximum deceleration (positive).
    :param minimum_path_length: [m] path kept ahead of an agent beyond ``target_velocity * headway_time``.
    :param radius: [m] agents farther than this from ego are removed for the rest of the run.
    :param open_loop_types: agent types that replay the log; the others (bar vehicles) vanish.
        :data:`NUPLAN_OPEN_LOOP_TYPES` is nuPlan's list (no bicycles).
    :param max_route_len: lanes remembered per agent (their red stop lines are obeyed).
    :param nuplan_starting_segment: pick each vehicle's starting lane by nuPlan's two slips too:
        the heading difference unwrapped (a vehicle heading -pi on a lane pointing +pi takes a
        turning connector instead), and a connector only inside an intersection (a vehicle on a
        bridge connector, the last 5 m of a lane linked straight to the next, is dropped). False
        (the default): the difference wrapped, and any connector where the centre is on no lane.
    """

    target_velocity: float = 10.0
    min_gap_to_lead_agent: float = 1.0
    headway_time: float = 1.5
    accel_max: float = 1.0
    decel_max: float = 2.0
    minimum_path_length: float = 20.0
    radius: float = 100.0
    open_loop_types: Tuple[int, ...] = OPEN_LOOP_TYPES
    max_route_len: int = 5
    nuplan_starting_segment: bool = False

    def __post_init__(self) -> None:
        for name in ("target_velocity", "headway_time", "accel_max", "decel_max", "radius"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise AgentPolicyError(f"IDMAgentsConfig.{name} must be positive, got {value}")
        for name in ("min_gap_to_lead_agent", "minimum_path_length"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise AgentPolicyError(f"IDMAgentsConfig.{name} must be non-negative, got {value}")
        if self.max_route_len < 1:
            raise AgentPolicyError(f"IDMAgentsConfig.max_route_len must be >= 1, got {self.max_route_len}")
        if int(AgentType.VEHICLE) in tuple(int(t) for t in self.open_loop_types):
            raise AgentPolicyError("IDMAgentsConfig.open_loop_types must not contain VEHICLE")
        object.__setattr__(self, "open_loop_types", tuple(int(t) for t in self.open_loop_types))

    def __repr__(self) -> str:
        """:return: the dataclass repr, less the fields of :data:`_LATER_FIELDS` that hold their defaults."""
        shown = [f for f in fields(self) if f.repr and not (f.name in _LATER_FIELDS and getattr(self, f.name) == _LATER_FIELDS[f.name])]
        return f"{type(self).__name__}({', '.join(f'{f.name}={getattr(self, f.name)!r}' for f in shown)})"

    @classmethod
    def from_text(cls, text: Optional[str]) -> "IDMAgentsConfig":
        """A config from command-line text (the cross-check scripts' ``--idm``).

        :param text: ``key=value,...`` over the fields; ``open_loop_types=nuplan`` is
            :data:`NUPLAN_OPEN_LOOP_TYPES`, ``open_loop_types=1+3`` lists AgentType values; empty: the defaults.
        :return: the config.
        """
        values: Dict[str, object] = {}
        for part in (text or "").split(","):
            if not part.strip():
                continue
            key, _, raw = (x.strip() for x in part.partition("="))
            if key not in cls.__dataclass_fields__:
                raise AgentPolicyError(f"unknown IDMAgentsConfig field '{key}'; fields: {', '.join(cls.__dataclass_fields__)}")
            default = getattr(cls(), key)
            if key == "open_loop_types":
                values[key] = NUPLAN_OPEN_LOOP_TYPES if raw == "nuplan" else tuple(int(t) for t in raw.split("+") if t)
            elif isinstance(default, bool):
                if raw.lower() not in ("true", "false"):
                    raise AgentPolicyError(f"IDMAgentsConfig.{key} takes true or false, got '{raw}'")
                values[key] = raw.lower() == "true"
            else:
                values[key] = type(default)(raw)
        return cls(**values)  # type: ignore[arg-type]


@dataclass(frozen=True)
class _Obstacles:
    """What an agent may follow this step, besides the other agents.

    :param geoms: [K] ego's box, then the open-loop boxes (nuPlan's occupancy-map order after the agents).
    :param speed: [K] speeds [m/s] (ego's; 0 for open-loop objects).
    :param heading: [K] headings [rad] (ego's; unused for the rest).
    """

    geoms: np.ndarray
    speed: np.ndarray
    heading: np.ndarray


class IDMAgents(AgentPolicy):
    """Reactive agents: vehicles are IDM agents on lane rails, everything else replays the log.

    See the module docstring for the rules (they are nuPlan's ``IDMAgents``).

    :param config: IDM and path parameters.
    :param vehicle: ego geometry (for ego's footprint).
    """

    def __init__(self, config: Optional[IDMAgentsConfig] = None, vehicle: VehicleParameters = PACIFICA) -> None:
        self._config = config or IDMAgentsConfig()
        self._vehicle = vehicle
        self._log: Optional[ScenarioLog] = None
        self._map: Optional[RoadMap] = None
        self._stop_lines: Dict[str, List[Polygon]] = {}
        self._open_loop_rows = np.zeros(0, dtype=np.int64)
        self._num_dropped = 0
        self._num_removed = 0
        self._reset_agents(0)

    @property
    def config(self) -> IDMAgentsConfig:
        """:return: the parameters."""
        return self._config

    def _reset_agents(self, n: int) -> None:
        self._rows = np.zeros(n, dtype=np.int64)  # [A] row in the log's tracks
        self._size = np.zeros((n, 2))  # [A] (length, width)
        self._progress = np.zeros(n)  # [A] station of the box centre along the rail (not clamped) [m]
        self._speed = np.zeros(n)  # [A] [m/s]
        self._target = np.zeros(n)  # [A] desired speed [m/s]
        self._active = np.zeros(n, dtype=bool)  # [A]
        self._poses = np.zeros((n, 3))  # [A, 3] box-centre pose at the present
        self._footprints = np.zeros(n, dtype=object)  # [A] occupancy: box + swept path ahead
        self._rails: List[Rail] = []
        self._routes: List[Deque[str]] = []  # lanes driven or planned, newest last
        self._end_lanes: List[Lane] = []

    def initialize(self, log: ScenarioLog, ego_state: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """Turn the vehicles seen at iteration 0 into IDM agents.

        :param log: the scenario.
        :param ego_state: [EgoIndex.SIZE] ego at iteration 0.
        :return: (states [N, AgentIndex.SIZE], valid [N]) at iteration 0.
        """
        cfg = self._config
        self._log = log
        self._map = road_map = bridged_map(log.map)
        tracks = log.agents
        k = log.step_index(0)
        self._stop_lines = {}
        for stop_line in road_map.stop_lines.values():
            self._stop_lines.setdefault(stop_line.lane_id, []).append(Polygon(stop_line.polygon))
        types = tracks.types
        # nuPlan lists the open-loop objects type by type, in the order of its config
        self._open_loop_rows = np.concatenate([np.nonzero(types == t)[0] for t in cfg.open_loop_types] or [np.zeros(0, np.int64)])
        vehicle_rows: np.ndarray = np.nonzero((types == int(AgentType.VEHICLE)) & tracks.valid[:, k])[0]

        open_loop_now = self._open_loop_rows[tracks.valid[self._open_loop_rows, k]]
        occupied = list(box_polygons(tracks.states[open_loop_now, k, :3], tracks.sizes[open_loop_now]))
        occupied.append(ego_footprint(ego_state, self._vehicle))
        ego_speed = float(np.hypot(ego_state[EgoIndex.VX], ego_state[EgoIndex.VY]))

        kept: List[Tuple[int, Lane, float, float, Polygon]] = []
        self._num_dropped = 0
        wrap, connectors_at = True, None
        if cfg.nuplan_starting_segment:  # nuPlan's intersection layer: the core map's connector roadblocks
            wrap, connectors_at = False, lambda xy: any(rb.is_connector for rb in log.map.roadblocks_containing(xy))
        for row in vehicle_rows:
            state = tracks.states[row, k]
            lane = starting_lane(road_map, state[: AgentIndex.HEADING + 1], wrap, connectors_at)
            if lane is None:
                self._num_dropped += 1
                continue
            station = float(LineString(lane.centerline).project(shapely.Point(float(state[0]), float(state[1]))))
            box = box_polygons(snapped_pose(lane.centerline, state[:2])[None], tracks.sizes[row][None])[0]
            if shapely.intersects(box, np.asarray(occupied, dtype=object)).any():
                self._num_dropped += 1
                continue
            occupied.append(box)
            speed = float(np.hypot(state[AgentIndex.VX], state[AgentIndex.VY]))
            kept.append((int(row), lane, station, speed if np.isfinite(speed) else ego_speed, box))

        self._reset_agents(len(kept))
        for a, (row, lane, station, speed, box) in enumerate(kept):
            self._rows[a], self._size[a] = row, tracks.sizes[row]
            self._progress[a], self._speed[a] = station, speed
            self._target[a] = lane.speed_limit or cfg.target_velocity
            rail = rail_from_poses(baseline_poses(lane.centerline))
            self._rails.append(rail)
            self._poses[a] = rail.at(np.array([self._bounded(a)]))[0]
            self._footprints[a] = box  # nuPlan starts from the snapped box (its heading from 0.5 m ahead)
            self._routes.append(deque([lane.id], maxlen=cfg.max_route_len))
            self._end_lanes.append(lane)
        self._active[:] = True
        self._num_removed = 0
        return self._observe(k)

    def propagate(self, iteration: int, ego_state: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """One IDM step of every active agent, one after another, reacting to ego at ``iteration``.

        :param iteration: present iteration.
        :param ego_state: [EgoIndex.SIZE] ego at ``iteration``.
        :return: (states [N, AgentIndex.SIZE], valid [N]) at ``iteration + 1``.
        """
        if self._log is None:
            raise AgentPolicyError("IDMAgents.propagate called before initialize")
        cfg, log = self._config, self._log
        k_next = log.step_index(iteration + 1)

        ego_centre = rear_axle_to_center(ego_state[: EgoIndex.HEADING + 1], self._vehicle)
        far = self._active & (np.linalg.norm(self._poses[:, :2] - ego_centre[:2], axis=-1) > cfg.radius)
        self._num_removed += int(far.sum())
        self._active &= ~far
        act = np.nonzero(self._active)[0]  # [A']
        if len(act) == 0:
            return self._observe(k_next)

        lights = log.traffic_lights.at(k_next)
        red = {lid for lid, s in lights.items() if s == TrafficLightStatus.RED}
        green = {lid for lid, s in lights.items() if s == TrafficLightStatus.GREEN}
        obstacles = self._obstacles(k_next, ego_state, ego_centre)
        for a in act:  # nuPlan's dictionary order: the vehicles' order in the log
            self._plan_route(int(a), red, green)
            gap, lead_speed, length_rear = self._leader(int(a), act, obstacles, red)
            self._target[a] = self._end_lanes[a].speed_limit or self._target[a]
            acc = idm_acceleration(
                self._speed[a],
                gap - length_rear,
                lead_speed,
                self._target[a],
                cfg.min_gap_to_lead_agent,
                cfg.headway_time,
                cfg.accel_max,
                cfg.decel_max,
            )
            progress, speed = idm_step(self._progress[a], self._speed[a], acc, log.dt)
            self._progress[a], self._speed[a] = float(progress), float(speed)
            self._update_footprint(int(a))
        return self._observe(k_next)

    def report(self) -> Dict[str, object]:
        """:return: IDM agent count, vehicles dropped at start, agents removed for range."""
        return {
            "num_idm_agents": int(len(self._rows)),
            "num_dropped_vehicles": self._num_dropped,
            "num_removed_out_of_range": self._num_removed,
        }

    # ------------------------------------------------------------------ internals
    def _bounded(self, a: int) -> float:
        """:param a: agent. :return: [m] its progress clamped to its rail."""
        return float(np.clip(self._progress[a], 0.0, self._rails[a].end))

    def _obstacles(self, k_next: int, ego_state: np.ndarray, ego_centre: np.ndarray) -> _Obstacles:
        """:param k_next: log step of the next iteration (nuPlan reads its open-loop objects there).
        :param ego_state: [EgoIndex.SIZE] ego at the present. :param ego_centre: [3] ego's box centre.
        :return: ego and the open-loop objects as obstacles."""
        assert self._log is not None  # set by initialize; only propagate calls this, after checking
        tracks = self._log.agents
        rows = self._open_loop_rows[tracks.valid[self._open_loop_rows, k_next]]
        geoms = box_polygons(
            np.concatenate([ego_centre[None], tracks.states[rows, k_next, :3]]),
            np.concatenate([[[self._vehicle.length, self._vehicle.width]], tracks.sizes[rows]]),
        )
        ego_speed = float(np.hypot(ego_state[EgoIndex.VX], ego_state[EgoIndex.VY]))
        speed = np.concatenate([[ego_speed], np.zeros(len(rows))])
        heading = np.concatenate([[ego_state[EgoIndex.HEADING]], np.zeros(len(rows))])
        return _Obstacles(geoms, speed, heading)

    def _leader(self, a: int, act: np.ndarray, obstacles: _Obstacles, red: set) -> Tuple[float, float, float]:
        """Agent ``a``'s leader (nuPlan's ``IDMAgentManager.propagate_agents``): the obstacle nearest
        its footprint among those intersecting its path-to-go corridor.

        The candidates are laid out as nuPlan's occupancy map holds them (agents in log order, ego,
        open-loop objects, this agent's red stop lines) and the nearest is found with an STRtree
        built the same way, so even ties (footprints already touching) resolve to the same obstacle.

        :param a: the agent.
        :param act: [A'] active agents (in order).
        :param obstacles: ego and the open-loop objects.
        :param red: lane connector ids with a RED light.
        :return: (gap [m], the leader's speed along the agent's heading [m/s], the length to
            subtract from the gap: 0 with a leader, half the agent's length for the path's end).
        """
        stop_geoms = [g for lid in dict.fromkeys(self._routes[a]) if lid in red for g in self._stop_lines.get(lid, [])]
        geoms = np.concatenate([self._footprints[act], obstacles.geoms, np.asarray(stop_geoms, dtype=object)])
        n_agents, n_fixed = len(act), len(obstacles.geoms)
        corridor = shapely.buffer(LineString(path_to_go(self._rails[a], self._bounded(a))[:, :2]), self._size[a, 1] / 2.0, cap_style="flat")
        hits = shapely.STRtree(geoms).query(corridor)  # nuPlan's occupancy-map query, itself among the hits
        hits = hits[shapely.intersects(geoms[hits], corridor) & (hits != int(np.searchsorted(act, a)))]
        if len(hits) == 0:  # free road: the end of the path stands still
            return self._rails[a].end - self._progress[a], 0.0, self._size[a, 0] / 2.0
        own = self._footprints[a]
        nearest = int(hits[shapely.STRtree(geoms[hits]).nearest(own)])
        gap = float(shapely.distance(own, geoms[nearest]))
        if nearest < n_agents:
            b = int(act[nearest])
            speed, heading = self._speed[b], self._poses[b, 2]
        elif nearest < n_agents + n_fixed:
            speed, heading = obstacles.speed[nearest - n_agents], obstacles.heading[nearest - n_agents]
        else:  # a stop line
            speed, heading = 0.0, self._poses[a, 2]
        relative = float(np.angle(np.exp(1j * (heading - self._poses[a, 2]))))
        return gap, float(speed * np.cos(relative)), 0.0

    def _plan_route(self, a: int, red: set, green: set) -> None:
        """Extend agent ``a``'s rail over lane successors (nuPlan's ``IDMAgent.plan_route``).

        :param a: the agent.
        :param red: lane connector ids with a RED light.
        :param green: lane connector ids with a GREEN light.
        """
        assert self._map is not None  # set by initialize; only propagate calls this, after checking
        cfg, road_map = self._config, self._map
        # the target speed of the test is the one the agent had when it last moved (nuPlan reads
        # the new end lane's limit only in propagate)
        while self._rails[a].end - self._progress[a] < cfg.minimum_path_length + self._target[a] * cfg.headway_time:
            allowed = []
            for lid in self._end_lanes[a].successors:
                lane = road_map.lane(lid)
                if (lane.has_traffic_light and lid in green) or (not lane.has_traffic_light and lid not in red):
                    allowed.append(lane)
            if not allowed:
                break
            curvature = [abs(baseline_curvature_at_start(ln.centerline)) for ln in allowed]
            lane = allowed[int(np.argmin(curvature))]  # ties: the first successor
            poses = np.concatenate([path_to_go(self._rails[a], self._bounded(a)), baseline_poses(lane.centerline)])
            self._rails[a] = rail_from_poses(poses)
            self._progress[a] = 0.0  # the new rail starts at the present position (nuPlan restarts progress at 0)
            self._routes[a].append(lane.id)
            self._end_lanes[a] = lane

    def _update_footprint(self, a: int) -> None:
        """Agent ``a``'s new pose and occupancy footprint: the box plus the rail covered in
        ``headway_time``, buffered by half the width (nuPlan's ``projected_footprint``).

        :param a: the agent.
        """
        rail, p = self._rails[a], self._bounded(a)
        length, width = self._size[a]
        lo = float(np.clip(self._progress[a] - length / 2.0, 0.0, rail.end))
        hi = float(np.clip(self._progress[a] + length / 2.0 + self._speed[a] * self._config.headway_time, 0.0, rail.end))
        self._poses[a] = rail.at(np.array([p]))[0]
        swept = shapely.buffer(LineString(rail_piece(rail, lo, hi)), width / 2.0, cap_style="flat")
        box = box_polygons(self._poses[a][None], self._size[a][None])[0]
        self._footprints[a] = shapely.union(swept, box)

    def _observe(self, k: int) -> Tuple[np.ndarray, np.ndarray]:
        """:param k: log step of the present. :return: (states [N, AgentIndex.SIZE], valid [N]) of all log agents."""
        assert self._log is not None  # set by initialize, which runs first
        tracks = self._log.agents
        states = np.zeros((tracks.num_agents, AgentIndex.SIZE))
        valid = np.zeros(tracks.num_agents, dtype=bool)
        rows = self._open_loop_rows
        states[rows] = tracks.states[rows, k]
        valid[rows] = tracks.valid[rows, k]
        act = np.nonzero(self._active)[0]
        rows = self._rows[act]
        heading = self._poses[act, 2]
        states[rows, : AgentIndex.HEADING + 1] = self._poses[act]
        states[rows, AgentIndex.VX] = self._speed[act] * np.cos(heading)
        states[rows, AgentIndex.VY] = self._speed[act] * np.sin(heading)
        valid[rows] = True
        return states, valid
