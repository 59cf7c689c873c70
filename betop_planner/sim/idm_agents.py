"""nuPlan-style IDM agents (reactive), the simulator's policy for the CLS-R challenge.

Reactive agents follow nuPlan's ``IDMAgents`` observation (``idm_agents_observation.yaml``):

- Only vehicles observed at iteration 0 become IDM agents. A vehicle first seen later never
  appears (nuPlan builds its agents from ``initial_tracked_objects`` only). A vehicle whose centre
  is on no lane / lane connector, or whose box snapped onto the lane's centreline overlaps ego, an
  open-loop object or an earlier agent, is dropped for the whole run, as nuPlan drops it.
- Each agent rides its lane's centreline ("map rails"), box centre on the centreline, at the speed
  of its logged velocity. Its path is extended over lane successors whenever less than
  ``minimum_path_length + target_velocity * headway_time`` lies ahead: the successor with the least
  curvature at its start wins; a connector with a traffic light is entered only on GREEN, one
  without only when not RED. So a red light ends the path at the stop line and IDM stops there.
- Every step the leader is the obstacle nearest (polygon distance) to the agent's own occupancy
  footprint among those intersecting its path-to-go corridor (half-width = agent width / 2): ego,
  other IDM agents (their projected footprints: box + ``v * headway_time`` ahead), open-loop
  objects (speed 0), and the stop lines of RED connectors on the agent's route (speed 0). With no
  leader, the end of the path is the leader (speed 0, gap = path left - length / 2).
- IDM parameters are nuPlan's (target 10 m/s unless the lane has a speed limit, min gap 1 m,
  headway 1.5 s, accel 1 m/s^2, decel 2 m/s^2); agents farther than 100 m from ego are removed.

Deviations, both for speed: (1) all agents are updated simultaneously from the previous step's
footprints (nuPlan updates them one after another, so an agent late in its dictionary sees the
already-moved footprints of earlier ones, one 0.1 s step newer); this also makes the result
independent of agent order. (2) Agents ride centrelines thinned by Douglas-Peucker with a 1 cm
tolerance (:func:`thin_polyline`), so no pose moves by more than 1 cm.

Open-loop objects (pedestrians, bicycles, static objects) replay the log, including those that
appear later. nuPlan's config lists PEDESTRIAN and the static kinds but not BICYCLE, so in nuPlan
bicycles vanish from the reactive challenge; here they replay the log (the project's choice).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Deque, Dict, List, Optional, Tuple

import numpy as np
import shapely
from shapely.geometry import Polygon

from betop_planner.common.geometry import arc_length, interpolate_polyline, project_points, wrap_angle
from betop_planner.common.idm import idm_acceleration, idm_step
from betop_planner.common.state import AgentIndex, AgentType, EgoIndex, TrafficLightStatus
from betop_planner.common.vehicle import PACIFICA, VehicleParameters, rear_axle_to_center
from betop_planner.maps.map_model import Lane
from betop_planner.scene import ScenarioLog
from betop_planner.sim.agents import AgentPolicy, AgentPolicyError, ego_footprint
from betop_planner.sim.lane_rails import JUNCTION_EPS, box_polygons, interpolate_padded_polylines, start_curvature, starting_lane, thin_polyline

#: agent types that replay the log in the reactive challenge (everything that is not a vehicle)
OPEN_LOOP_TYPES: Tuple[int, ...] = (int(AgentType.PEDESTRIAN), int(AgentType.BICYCLE), int(AgentType.STATIC))


@dataclass(frozen=True)
class IDMAgentsConfig:
    """Parameters of the reactive agents (nuPlan's ``idm_agents_observation.yaml``).

    :param target_velocity: [m/s] desired speed where the lane has no speed limit.
    :param min_gap_to_lead_agent: [m] IDM minimum gap.
    :param headway_time: [s] IDM time headway; also how far ahead an agent's footprint is projected.
    :param accel_max: [m/s^2] maximum acceleration.
    :param decel_max: [m/s^2] maximum deceleration (positive).
    :param minimum_path_length: [m] path kept ahead of an agent beyond ``target_velocity * headway_time``.
    :param radius: [m] agents farther than this from ego are removed for the rest of the run.
    :param open_loop_types: agent types that replay the log.
    :param max_route_len: lanes remembered per agent (their red stop lines are obeyed).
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


class IDMAgents(AgentPolicy):
    """Reactive agents: vehicles are IDM agents on lane rails, everything else replays the log.

    See the module docstring for the rules (they are nuPlan's ``IDMAgents``). The A agents' state
    is held as arrays over A; each agent's path is a polyline, packed into [A, P] arrays whenever
    a path changes (only when a lane is appended), so a step is a handful of batched operations.

    :param config: IDM and path parameters.
    :param vehicle: ego geometry (for ego's footprint).
    """

    def __init__(self, config: Optional[IDMAgentsConfig] = None, vehicle: VehicleParameters = PACIFICA) -> None:
        self._config = config or IDMAgentsConfig()
        self._vehicle = vehicle
        self._log: Optional[ScenarioLog] = None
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
        self._progress = np.zeros(n)  # [A] station of the box centre along the path [m]
        self._speed = np.zeros(n)  # [A] [m/s]
        self._target = np.zeros(n)  # [A] desired speed [m/s]
        self._active = np.zeros(n, dtype=bool)  # [A]
        self._poses = np.zeros((n, 3))  # [A, 3] box-centre pose at the present
        self._footprints = np.zeros((n, 2), dtype=object)  # [A, 2] occupancy: swept path ahead, box
        self._paths: List[np.ndarray] = []  # A x [P_a, 2]
        self._routes: List[Deque[str]] = []  # lanes driven or planned, newest last
        self._end_lanes: List[Lane] = []
        self._pack()

    def _pack(self) -> None:
        """Pack the paths into padded arrays (padding repeats the last point)."""
        n = len(self._paths)
        counts = np.array([len(p) for p in self._paths], dtype=np.int64)
        width = int(counts.max()) if n else 2
        self._pts = np.zeros((n, width, 2))  # [A, P, 2]
        self._st = np.zeros((n, width))  # [A, P]
        for a, path in enumerate(self._paths):
            st = arc_length(path)
            self._pts[a, : len(path)], self._pts[a, len(path) :] = path, path[-1]
            self._st[a, : len(path)], self._st[a, len(path) :] = st, st[-1]
        self._cnt = counts
        self._end = self._st[np.arange(n), counts - 1] if n else np.zeros(0)  # [A] path length

    def initialize(self, log: ScenarioLog, ego_state: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """Turn the vehicles seen at iteration 0 into IDM agents.

        :param log: the scenario.
        :param ego_state: [EgoIndex.SIZE] ego at iteration 0.
        :return: (states [N, AgentIndex.SIZE], valid [N]) at iteration 0.
        """
        cfg = self._config
        self._log = log
        tracks = log.agents
        k = log.step_index(0)
        self._stop_lines = {}
        for stop_line in log.map.stop_lines.values():
            self._stop_lines.setdefault(stop_line.lane_id, []).append(Polygon(stop_line.polygon))
        types = tracks.types
        self._open_loop_rows = np.nonzero(np.isin(types, cfg.open_loop_types))[0]
        vehicle_rows: np.ndarray = np.nonzero((types == int(AgentType.VEHICLE)) & tracks.valid[:, k])[0]

        open_loop_now = self._open_loop_rows[tracks.valid[self._open_loop_rows, k]]
        occupied = list(box_polygons(tracks.states[open_loop_now, k, :3], tracks.sizes[open_loop_now]))
        occupied.append(ego_footprint(ego_state, self._vehicle))
        ego_speed = float(np.hypot(ego_state[EgoIndex.VX], ego_state[EgoIndex.VY]))

        kept: List[Tuple[int, Lane, np.ndarray, float, float, Polygon, np.ndarray]] = []
        self._num_dropped = 0
        for row in vehicle_rows:
            state = tracks.states[row, k]
            lane = starting_lane(log.map, state[: AgentIndex.HEADING + 1])
            if lane is None:
                self._num_dropped += 1
                continue
            rail = thin_polyline(lane.centerline)
            station = float(project_points(rail, state[:2])[0])
            snapped = interpolate_polyline(rail, station)
            box = box_polygons(snapped[None], tracks.sizes[row][None])[0]
            if shapely.intersects(box, np.asarray(occupied, dtype=object)).any():
                self._num_dropped += 1
                continue
            occupied.append(box)
            speed = float(np.hypot(state[AgentIndex.VX], state[AgentIndex.VY]))
            kept.append((int(row), lane, rail, station, speed if np.isfinite(speed) else ego_speed, box, snapped))

        self._reset_agents(len(kept))
        for a, (row, lane, rail, station, speed, box, snapped) in enumerate(kept):
            self._rows[a], self._size[a] = row, tracks.sizes[row]
            self._progress[a], self._speed[a] = station, speed
            self._target[a] = lane.speed_limit or cfg.target_velocity
            self._poses[a], self._footprints[a] = snapped, (box, box)  # nuPlan starts from the bare box
            self._paths.append(rail)
            self._routes.append(deque([lane.id], maxlen=cfg.max_route_len))
            self._end_lanes.append(lane)
        self._active[:] = True
        self._pack()
        self._num_removed = 0
        return self._observe(k)

    def propagate(self, iteration: int, ego_state: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """One IDM step of every active agent, reacting to ego at ``iteration``.

        :param iteration: present iteration.
        :param ego_state: [EgoIndex.SIZE] ego at ``iteration``.
        :return: (states [N, AgentIndex.SIZE], valid [N]) at ``iteration + 1``.
        """
        if self._log is None:
            raise AgentPolicyError("IDMAgents.propagate called before initialize")
        cfg, log = self._config, self._log
        k, k_next = log.step_index(iteration), log.step_index(iteration + 1)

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
        short = act[self._end[act] - self._progress[act] < cfg.minimum_path_length + self._target[act] * cfg.headway_time]
        if any([self._plan_route(int(a), red, green) for a in short]):
            self._pack()

        gap, lead_speed = self._leaders(act, k, ego_state, ego_centre, red)

        acc = idm_acceleration(
            self._speed[act],
            gap,
            lead_speed,
            self._target[act],
            cfg.min_gap_to_lead_agent,
            cfg.headway_time,
            cfg.accel_max,
            cfg.decel_max,
        )
        self._progress[act], self._speed[act] = idm_step(self._progress[act], self._speed[act], acc, log.dt)
        self._update_footprints(act)
        return self._observe(k_next)

    def report(self) -> Dict[str, object]:
        """:return: IDM agent count, vehicles dropped at start, agents removed for range."""
        return {
            "num_idm_agents": int(len(self._rows)),
            "num_dropped_vehicles": self._num_dropped,
            "num_removed_out_of_range": self._num_removed,
        }

    # ------------------------------------------------------------------ internals
    def _leaders(self, act: np.ndarray, k: int, ego_state: np.ndarray, ego_centre: np.ndarray, red: set) -> Tuple[np.ndarray, np.ndarray]:
        """Each active agent's leader: the obstacle nearest its footprint among those in its path-to-go corridor.

        :param act: [A'] active agent indices.
        :param k: log step of the present.
        :param ego_state: [EgoIndex.SIZE] ego at the present.
        :param ego_centre: [3] ego's box-centre pose.
        :param red: lane connector ids with a RED light.
        :return: (gap [A'] to the leader, or to the path's end when there is none [m], the leader's
            speed along the agent's heading [A'] [m/s]).
        """
        log = self._log
        assert log is not None  # set by initialize; only propagate calls this, after checking
        # obstacles: ego, every active agent's footprint, open-loop objects now, red stop lines on routes
        tracks = log.agents
        ol_rows = self._open_loop_rows[tracks.valid[self._open_loop_rows, k]]
        route_red = [set(self._routes[a]) & red for a in act] if red else [set() for _ in act]
        stop_lanes = sorted(set().union(*route_red))
        stop_geoms = [(lid, poly) for lid in stop_lanes for poly in self._stop_lines.get(lid, [])]
        n_a, n_ol, n_sl = len(act), len(ol_rows), len(stop_geoms)
        boxes = box_polygons(  # ego and the open-loop objects in one call
            np.concatenate([ego_centre[None], tracks.states[ol_rows, k, :3]]),
            np.concatenate([[[self._vehicle.length, self._vehicle.width]], tracks.sizes[ol_rows]]),
        )
        n_obstacles = 1 + n_a + n_ol + n_sl  # [G]: ego, agents, open-loop objects, stop lines
        own = self._footprints[act]  # [A', 2] each agent's footprint as two parts (swept path, box)
        # an agent's footprint is the union of its two parts; distance and intersection with a union
        # are the min / any over the parts, so the parts are indexed separately instead of unioned
        parts = np.concatenate([boxes[:1], own[:, 0], own[:, 1], boxes[1:], np.asarray([g for _, g in stop_geoms], dtype=object)])
        owner = np.concatenate([[0], 1 + np.arange(n_a), 1 + np.arange(n_a), 1 + n_a + np.arange(n_ol), 1 + n_a + n_ol + np.arange(n_sl)]).astype(
            np.int64
        )  # [parts] obstacle of each part
        ego_speed = float(np.hypot(ego_state[EgoIndex.VX], ego_state[EgoIndex.VY]))
        geom_speed = np.concatenate([[ego_speed], self._speed[act], np.zeros(n_ol + n_sl)])  # [G]
        geom_heading = np.concatenate([[ego_state[EgoIndex.HEADING]], self._poses[act, 2], np.zeros(n_ol + n_sl)])  # [G]
        applies = np.ones((n_a, n_obstacles), dtype=bool)  # [A', G] may lead: not itself; stop lines of own route only
        applies[np.arange(n_a), 1 + np.arange(n_a)] = False
        if n_sl:
            applies[:, 1 + n_a + n_ol :] = np.array([[lid in rr for lid, _ in stop_geoms] for rr in route_red])

        # [A'] path-to-go (present pose to the path's end) swept by the agent's half width
        last = self._pts[act, self._cnt[act] - 1]  # [A', 2]
        ends = np.stack([self._poses[act], np.concatenate([last, self._poses[act, 2:]], -1)], 1)  # [A', 2, 3]
        to_go = self._sub_paths(act, self._progress[act], self._end[act], ends)
        corridors = shapely.buffer(to_go, self._size[act, 1] / 2.0, cap_style="flat")
        ai, pi = shapely.STRtree(parts).query(corridors, predicate="intersects")  # (agent, part) pairs
        gi = owner[pi]
        keep = applies[ai, gi]
        ai, pi, gi = ai[keep], pi[keep], gi[keep]
        dist = np.full((n_a, n_obstacles), np.inf)  # [A', G] footprint-to-obstacle distance of the hits
        if len(ai):
            d = np.minimum(shapely.distance(own[ai, 0], parts[pi]), shapely.distance(own[ai, 1], parts[pi]))
            np.minimum.at(dist, (ai, gi), d)
        nearest = np.argmin(dist, axis=1)  # [A']
        has_leader = np.isfinite(dist[np.arange(n_a), nearest])
        rel_heading = wrap_angle(geom_heading[nearest] - self._poses[act, 2])
        lead_speed = np.where(has_leader, geom_speed[nearest] * np.cos(rel_heading), 0.0)
        # no leader: the end of the path is a standing leader (nuPlan)
        gap = np.where(has_leader, dist[np.arange(n_a), nearest], self._end[act] - self._progress[act] - self._size[act, 0] / 2.0)
        return gap, lead_speed

    def _plan_route(self, a: int, red: set, green: set) -> bool:
        """Extend agent ``a``'s path over lane successors (nuPlan's ``IDMAgent.plan_route``).

        :return: True when the path changed (the packed arrays must be rebuilt).
        """
        assert self._log is not None  # set by initialize; only propagate calls this, after checking
        cfg, road_map = self._config, self._log.map
        path = self._paths[a]
        stations = arc_length(path)
        progress = float(np.clip(self._progress[a], 0.0, stations[-1]))
        changed = False
        while stations[-1] - progress < cfg.minimum_path_length + self._target[a] * cfg.headway_time:
            allowed = []
            for lid in self._end_lanes[a].successors:
                lane = road_map.lane(lid)
                if (lane.has_traffic_light and lid in green) or (not lane.has_traffic_light and lid not in red):
                    allowed.append(lane)
            if not allowed:
                break
            lane = min(allowed, key=start_curvature)  # ties: first successor in map order
            # the new path starts at the present position (nuPlan restarts progress at 0)
            ahead = path[stations > progress + JUNCTION_EPS]
            path = np.concatenate([self._poses[a, None, :2], ahead, thin_polyline(lane.centerline)])
            path = path[np.concatenate([[True], np.linalg.norm(np.diff(path, axis=0), axis=-1) > JUNCTION_EPS])]
            stations, progress = arc_length(path), 0.0
            self._routes[a].append(lane.id)
            self._end_lanes[a] = lane
            if lane.speed_limit:
                self._target[a] = float(lane.speed_limit)
            changed = True
        if changed:
            self._paths[a] = path
            self._progress[a] = 0.0
        return changed

    def _sub_paths(self, act: np.ndarray, start: np.ndarray, stop: np.ndarray, ends: Optional[np.ndarray] = None) -> np.ndarray:
        """Pieces of the agents' paths as line strings.

        :param act: [R] agent indices.
        :param start: [R] first station (clamped to the path).
        :param stop: [R] last station (clamped, at least ``start``).
        :param ends: [R, 2, 3] path poses at the clamped start and stop, when the caller has them.
        :return: [R] line strings; a piece shorter than a millimetre is a millimetre along the heading.
        """
        lo = np.clip(start, 0.0, self._end[act])
        hi = np.clip(np.maximum(stop, lo), 0.0, self._end[act])
        if ends is None:
            ends = interpolate_padded_polylines(self._pts[act], self._st[act], self._cnt[act], np.stack([lo, hi], -1))
        ends = np.array(ends, dtype=np.float64)  # [R, 2, 3], a copy: degenerate pieces are edited below
        degenerate = hi - lo < JUNCTION_EPS
        step = JUNCTION_EPS * np.stack([np.cos(ends[:, 0, 2]), np.sin(ends[:, 0, 2])], -1)
        ends[degenerate, 1, :2] = ends[degenerate, 0, :2] + step[degenerate]
        st = self._st[act]  # [R, P]
        inner = (st > lo[:, None] + JUNCTION_EPS) & (st < hi[:, None] - JUNCTION_EPS) & ~degenerate[:, None]
        coords = np.concatenate([ends[:, :1, :2], self._pts[act], ends[:, 1:, :2]], 1)  # [R, P + 2, 2]
        mask = np.concatenate([np.ones((len(act), 1), bool), inner, np.ones((len(act), 1), bool)], 1)
        return shapely.linestrings(coords[mask], indices=np.nonzero(mask)[0])

    def _update_footprints(self, act: np.ndarray) -> None:
        """New poses and occupancy footprints: the box plus the path covered in ``headway_time``
        (nuPlan's ``projected_footprint``).

        :param act: [R] agent indices.
        """
        end = self._end[act]
        p = np.clip(self._progress[act], 0.0, end)
        length, width = self._size[act, 0], self._size[act, 1]
        lo = np.clip(p - length / 2.0, 0.0, end)
        hi = np.clip(p + length / 2.0 + self._speed[act] * self._config.headway_time, lo, end)
        at = interpolate_padded_polylines(self._pts[act], self._st[act], self._cnt[act], np.stack([p, lo, hi], -1))  # [R, 3, 3]
        self._poses[act] = at[:, 0]
        swept = self._sub_paths(act, lo, hi, at[:, 1:])
        self._footprints[act, 0] = shapely.buffer(swept, width / 2.0, cap_style="flat")
        self._footprints[act, 1] = box_polygons(self._poses[act], self._size[act])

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
