"""The rule-based, interaction-aware driver that moves every synthetic actor, ego expert included.

One mechanism for everyone, simulated jointly step by step:

- *lateral*: follow a reference path (lane centrelines) at a lateral offset; lane changes and
  passing manoeuvres are smooth (quintic) blends of the offset over a few metres of travel;
- *longitudinal*: IDM (``common.idm``) against the most constraining of: the leader found by
  projecting every other actor onto the path (occupancy with box extents), stop lines at red
  lights and stop signs, conflict zones it must yield at, the end of its lane, and a gap it opens
  for a polite lane-change partner;
- *right of way* at conflict zones (crossings, merges): a rank from the rules (pedestrians on a
  crosswalk > uncontrolled straight / right > uncontrolled left > stop-controlled), ties settled
  by arrival order (first stopped at a stop sign, or first predicted at the zone) and locked once
  both are close; the lower-ranked actor still goes when the time gap to the other's arrival is
  above its accepted gap, and a higher-ranked one gives way to an actor already committed;
- *personality* per actor (assertive vs yielding: desired speed, headway, accepted gaps,
  politeness, arrival bias), drawn from the scenario's seeded generator.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from betop_planner.common.geometry import wrap_angle
from betop_planner.common.idm import idm_acceleration, idm_step
from betop_planner.common.state import DT, AgentType, TrafficLightStatus
from betop_planner.scenarios.conflicts import ConflictZone, find_conflicts
from betop_planner.scenarios.paths import ActorPath, project_onto_samples

OCCUPANCY_MARGIN = 0.3  # [m] lateral clearance added to box half widths
CONFLICT_MARGIN = 0.6  # [m] added to half widths when finding conflict zones
STOP_MARGIN = 0.5  # [m] stop this far before a stop line / zone entry
WINDOW_BEHIND, WINDOW_AHEAD = 60, 160  # [samples] of the path searched for other actors
HARD_DECEL = 4.5  # [m/s^2] braking that defines "cannot stop any more" (committed)
YELLOW_DECEL = 3.0  # [m/s^2] an actor stops at yellow when it can at this deceleration
STOP_SIGN_WAIT = 10  # [steps] standing time required at a stop sign
ORDER_LOCK_DISTANCE = 35.0  # [m] arrival order at a zone is fixed once both are this close
LANE_CHANGE_TIME = 3.0  # [s] duration of a lane change blend at speed
MIN_BLEND_DISTANCE = 20.0  # [m] keeps the heading change of a lane-width blend under ~20 deg (trackable by nuPlan's LQR)
PASS_WAIT_GAP = 12.0  # [m] where an actor waits behind a standing obstacle (or its lane end) to have room to swerve
PASS_RETURN_GAP = 3.0  # [m] clearance past the obstacle before returning to the lane
PASS_RETURN_HEADWAY = 1.5  # [s] extra return gap per m/s of a moving passed actor
SIGNAL_DISTANCE = 40.0  # [m] polite followers react to a signalling actor this close behind it
PREDICTION_STEP = 0.5  # [s] time grid of the gap checks
IMPATIENCE_TIME = 12.0  # [s] waiting this long shrinks the accepted lane-change gap to its floor
IMPATIENCE_FLOOR = 0.4


# ------------------------------------------------------------------------------------- specs
@dataclass(frozen=True)
class Personality:
    """Driving style of one actor; ``assertiveness`` in [0, 1] sets all the others.

    :param assertiveness: 0 = very yielding, 1 = very assertive.
    :param speed_factor: desired speed over the speed limit.
    :param headway: [s] IDM time headway.
    :param min_gap: [m] IDM minimum gap.
    :param accel_max: [m/s^2] IDM maximum acceleration.
    :param decel_max: [m/s^2] IDM comfortable (and clipped) deceleration.
    :param accepted_gap: [s] time margin it needs before crossing in front of a priority actor.
    :param lane_change_gap: [s] time headway it needs to neighbours when changing lanes.
    :param politeness: [0, 1]; above 0.5 it opens a gap for a signalling neighbour.
    :param order_bias: [s] how much earlier than it really is it claims to arrive at a tie.
    """

    assertiveness: float
    speed_factor: float
    headway: float
    min_gap: float
    accel_max: float
    decel_max: float
    accepted_gap: float
    lane_change_gap: float
    politeness: float
    order_bias: float

    @staticmethod
    def from_assertiveness(u: float) -> "Personality":
        """:param u: assertiveness in [0, 1]. :return: the personality it implies."""
        if not 0.0 <= u <= 1.0:
            raise ValueError(f"assertiveness must lie in [0, 1], got {u}")
        return Personality(
            assertiveness=u,
            speed_factor=0.88 + 0.14 * u,
            headway=1.9 - 0.9 * u,
            min_gap=2.5 - 1.0 * u,
            accel_max=1.2 + 0.8 * u,
            decel_max=2.6 + 1.0 * u,
            accepted_gap=3.0 - 2.2 * u,
            lane_change_gap=1.3 - 0.8 * u,
            politeness=1.0 - u,
            order_bias=1.2 * u,
        )

    @staticmethod
    def sample(rng: np.random.Generator, low: float = 0.0, high: float = 1.0) -> "Personality":
        """:param rng: seeded generator. :param low: lowest assertiveness. :param high: highest. :return: a personality."""
        return Personality.from_assertiveness(float(rng.uniform(low, high)))


@dataclass(frozen=True)
class Maneuver:
    """A lateral manoeuvre an actor performs when the driver finds it safe.

    :param kind: 'lane_change' (move to target_offset and stay) or 'pass' (move to target_offset
        around ``obstacle_id``, then back to the start offset).
    :param target_offset: [m] lateral offset from the reference path to reach.
    :param earliest_step: no start before this step.
    :param lane_end_station: [m] lane change only: the start lane ends here (the actor stops before it).
    :param obstacle_id: pass only: the actor to pass.
    """

    kind: str
    target_offset: float
    earliest_step: int = 0
    lane_end_station: Optional[float] = None
    obstacle_id: Optional[str] = None

    def __post_init__(self) -> None:
        if self.kind not in ("lane_change", "pass"):
            raise ValueError(f"unknown manoeuvre kind '{self.kind}'; choose 'lane_change' or 'pass'")
        if self.kind == "pass" and self.obstacle_id is None:
            raise ValueError("a 'pass' manoeuvre needs an obstacle_id")


@dataclass(frozen=True)
class ActorSpec:
    """Everything the driver needs to move one actor.

    :param id: unique id ('ego' for the ego expert).
    :param agent_type: AgentType (EGO for the ego).
    :param length: [m] box length.
    :param width: [m] box width.
    :param path: reference path of the box centre.
    :param start_station: [m] initial station.
    :param start_speed: [m/s] initial speed.
    :param personality: driving style.
    :param spawn_step: first step it exists (it waits further while its start is occupied).
    :param depart_step: it stands still before this step (pedestrians waiting at the kerb).
    :param start_offset: [m] initial lateral offset (e.g. starting in the lane next to the path).
    :param maneuver: optional lateral manoeuvre.
    :param is_static: never moves (parked vehicles, objects).
    :param speed_schedule: ((step, factor), ...) piecewise-constant factor on the desired speed
        from each step on (a leader in stop-and-go traffic); factor < 0.05 means stop.
    """

    id: str
    agent_type: AgentType
    length: float
    width: float
    path: ActorPath
    start_station: float
    start_speed: float
    personality: Personality
    spawn_step: int = 0
    depart_step: int = 0
    start_offset: float = 0.0
    maneuver: Optional[Maneuver] = None
    is_static: bool = False
    speed_schedule: Tuple[Tuple[int, float], ...] = ()


@dataclass
class SimulationResult:
    """Trajectories of all actors over the simulated steps.

    :param ids: [N] actor ids, spec order.
    :param poses: [N, T, 3] box-centre poses.
    :param velocities: [N, T, 2] world-frame velocities.
    :param speeds: [N, T] speed along the path.
    :param stations: [N, T] station along the reference path.
    :param offsets: [N, T] lateral offset from the path.
    :param valid: [N, T] actor exists.
    :param zones: (i, j) -> conflict zones of actor i's path with actor j's (i-side first).
    :param yielded: [N, N] steps actor i spent yielding to actor j at a conflict zone.
    :param cooperated: [N, N] steps actor i spent opening a gap for a signalling actor j.
    :param maneuver_step: [N] step a manoeuvre started (-1 if never).
    :param light_stop_steps: [N] steps the actor was held by a red/yellow light or a stop sign.
    """

    ids: List[str]
    poses: np.ndarray
    velocities: np.ndarray
    speeds: np.ndarray
    stations: np.ndarray
    offsets: np.ndarray
    valid: np.ndarray
    zones: Dict[Tuple[int, int], List[ConflictZone]]
    yielded: np.ndarray
    cooperated: np.ndarray
    maneuver_step: np.ndarray
    light_stop_steps: np.ndarray

    def index(self, actor_id: str) -> int:
        """:param actor_id: id. :return: its row; KeyError naming the known ids if absent."""
        try:
            return self.ids.index(actor_id)
        except ValueError:
            raise KeyError(f"no actor '{actor_id}'; known: {self.ids}") from None

    def zone_entry_steps(self, i: int, j: int, lengths: Sequence[float]) -> Optional[Tuple[int, int]]:
        """Steps at which the fronts of actors i and j first reached their first conflict zone.

        :param i: actor row. :param j: actor row. :param lengths: [N] box lengths.
        :return: (step_i, step_j) with T for never, or None when the paths do not conflict.
        """
        zones = self.zones.get((i, j))
        if not zones:
            return None
        z = zones[0]
        t = self.stations.shape[1]
        out = []
        for k, start in ((i, z.start_a), (j, z.start_b)):
            reached = self.valid[k] & (self.stations[k] + lengths[k] / 2.0 >= start)
            out.append(int(np.argmax(reached)) if reached.any() else t)
        return out[0], out[1]


# ------------------------------------------------------------------------------------- helpers
def _smoothstep(x: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Quintic smoothstep and its derivative, clamped to [0, 1]."""
    x = np.clip(x, 0.0, 1.0)
    return x**3 * (10.0 - 15.0 * x + 6.0 * x**2), 30.0 * x**2 * (1.0 - x) ** 2


def _travel_time(distance: float, speed: float, accel: float, v_max: float) -> float:
    """Time to cover a distance from a speed, accelerating at ``accel`` up to ``v_max``."""
    distance = max(distance, 0.0)
    v0 = min(speed, v_max)
    t_acc = max(v_max - v0, 0.0) / accel
    d_acc = v0 * t_acc + 0.5 * accel * t_acc * t_acc
    if distance <= d_acc:
        return (-v0 + math.sqrt(v0 * v0 + 2.0 * accel * distance)) / accel
    return t_acc + (distance - d_acc) / max(v_max, 1e-3)


def _movement_rank(path: ActorPath, station: float) -> int:
    """Right-of-way rank of a vehicle at a zone on its path: stop-controlled < left turn < straight/right."""
    controls = [c for c in path.controls if c.station <= station + 1.0]
    if controls and controls[-1].kind == "stop_sign":
        return 0
    lane_start_idx = int(np.searchsorted(path.lane_starts, station, side="right") - 1)
    start = path.lane_starts[max(lane_start_idx, 0)]
    end = path.lane_starts[lane_start_idx + 1] if lane_start_idx + 1 < len(path.lane_starts) else path.length
    h = np.interp([start, end], path.stations, path.headings)
    turn = float(h[1] - h[0])
    return 10 if turn > 0.5 else 11


# ------------------------------------------------------------------------------------- simulation
class _Simulation:
    """Joint step-by-step simulation of all actors (internal; use :func:`simulate`)."""

    def __init__(
        self,
        specs: Sequence[ActorSpec],
        num_steps: int,
        light_status: Dict[str, np.ndarray],
    ) -> None:
        self.specs = list(specs)
        ids = [s.id for s in self.specs]
        if len(set(ids)) != len(ids):
            raise ValueError(f"actor ids must be unique, got {ids}")
        self.n, self.t = len(self.specs), num_steps
        self.lights = light_status
        n = self.n
        self.length = np.array([s.length for s in specs])
        self.width = np.array([s.width for s in specs])
        self.static = np.array([s.is_static for s in specs])
        self.is_ped = np.array([s.agent_type == AgentType.PEDESTRIAN for s in specs])
        p = [s.personality for s in specs]
        self.speed_factor = np.array([q.speed_factor for q in p])
        self.headway = np.array([q.headway for q in p])
        self.min_gap = np.array([q.min_gap for q in p])
        self.accel_max = np.array([q.accel_max for q in p])
        self.decel_max = np.array([q.decel_max for q in p])
        # padded path arrays for the vectorised occupancy search
        p_max = max(len(s.path.points) for s in specs) + WINDOW_AHEAD + WINDOW_BEHIND
        self.pts = np.zeros((n, p_max, 2))
        self.hdg = np.zeros((n, p_max))
        self.sta = np.zeros((n, p_max))
        self.num_pts = np.array([len(s.path.points) for s in specs])
        for i, s in enumerate(specs):
            k = len(s.path.points)
            self.pts[i, :k], self.hdg[i, :k], self.sta[i, :k] = s.path.points, s.path.headings, s.path.stations
            self.pts[i, k:], self.hdg[i, k:], self.sta[i, k:] = s.path.points[-1], s.path.headings[-1], s.path.stations[-1]
        self.limit = np.zeros((n, p_max))
        self.curve = np.zeros((n, p_max))
        for i, s in enumerate(specs):
            k = len(s.path.points)
            self.limit[i, :k], self.curve[i, :k] = s.path.speed_limit, s.path.curve_speed
            self.limit[i, k:], self.curve[i, k:] = s.path.speed_limit[-1], s.path.curve_speed[-1]
        self._v_des_step, self._v_des = -1, np.zeros(n)
        self._k_cache: Optional[Tuple[np.ndarray, np.ndarray]] = None
        self._fronts: List[float] = []
        # state
        self.s = np.array([s.start_station for s in specs], dtype=np.float64)
        self.v = np.array([0.0 if s.is_static else s.start_speed for s in specs], dtype=np.float64)
        self.active = np.zeros(n, dtype=bool)
        self.done = np.zeros(n, dtype=bool)
        self.blend_s0 = np.zeros((n, 2))
        self.blend_ds = np.ones((n, 2))
        self.blend_dd = np.zeros((n, 2))
        self.start_offset = np.array([s.start_offset for s in specs])
        self.maneuver_phase = np.zeros(n, dtype=np.int64)  # 0 pending, 1 out (pass), 2 done
        self.maneuver_step = np.full(n, -1)
        self.signalling = np.zeros(n, dtype=bool)
        self.wait_since = np.full(n, -1)  # step a pending manoeuvre first found no gap
        self.signal_followers: Dict[int, List[int]] = {}
        self.stop_count: Dict[Tuple[int, str], int] = {}
        self.arrival: Dict[Tuple[int, str], int] = {}
        self.order: Dict[Tuple[int, int, int], int] = {}
        self.going: Dict[Tuple[int, int, int], bool] = {}
        self.yielding_to = np.zeros((n, n), dtype=bool)
        self.held_station = np.full(n, np.inf)
        self.yield_prev, self.held_prev = self.yielding_to.copy(), self.held_station.copy()
        self.yielded = np.zeros((n, n), dtype=np.int64)
        self.cooperated = np.zeros((n, n), dtype=np.int64)
        self.light_stop_steps = np.zeros(n, dtype=np.int64)
        self.id_index = {s.id: i for i, s in enumerate(specs)}
        # conflict zones, computed once per distinct pair of path geometries
        cache: Dict[Tuple[str, str, float], List[ConflictZone]] = {}
        self.zones: Dict[Tuple[int, int], List[ConflictZone]] = {}
        for i in range(n):
            for j in range(i + 1, n):
                if self.static[i] or self.static[j] or specs[i].path.key == specs[j].path.key:
                    continue
                thr = round(float((self.width[i] + self.width[j]) / 2.0 + CONFLICT_MARGIN), 2)
                key = (specs[i].path.key, specs[j].path.key, thr)
                if key not in cache:
                    cache[key] = find_conflicts(specs[i].path, specs[j].path, thr)
                if cache[key]:
                    self.zones[(i, j)] = cache[key]
                    self.zones[(j, i)] = [z.swapped() for z in cache[key]]
        self.partners: List[List[int]] = [sorted(j for (a, j) in self.zones if a == i) for i in range(n)]
        self.ranks: Dict[Tuple[int, int, int], int] = {}
        for (i, j), zs in self.zones.items():
            for k, z in enumerate(zs):
                self.ranks[(i, j, k)] = self._rank(i, z.start_a)

    # --------------------------------------------------------------- geometry of the state
    def offset_at(self, rows: np.ndarray, stations: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """Lateral offset and its slope of actors ``rows`` at ``stations`` (broadcast)."""
        if not self.blend_dd.any():  # nobody has started a manoeuvre yet
            off = np.broadcast_to(self.start_offset[rows], np.shape(stations)).astype(np.float64)
            return off, np.zeros_like(off)
        x = (stations[..., None] - self.blend_s0[rows]) / self.blend_ds[rows]
        f, df = _smoothstep(x)
        off = self.start_offset[rows] + (self.blend_dd[rows] * f).sum(-1)
        slope = (self.blend_dd[rows] * df / self.blend_ds[rows]).sum(-1)
        return off, slope

    def poses(self) -> np.ndarray:
        """:return: [N, 3] current box-centre poses (vectorised interpolation along the paths)."""
        rows = np.arange(self.n)
        k = self._sample_index(self.s)
        s = np.clip(self.s, 0.0, self.sta[rows, self.num_pts - 1])
        s0, s1 = self.sta[rows, k], self.sta[rows, k + 1]
        t = np.clip((s - s0) / np.maximum(s1 - s0, 1e-9), 0.0, 1.0)
        xy = self.pts[rows, k] * (1.0 - t)[:, None] + self.pts[rows, k + 1] * t[:, None]
        h = self.hdg[rows, k] * (1.0 - t) + self.hdg[rows, k + 1] * t
        off, slope = self.offset_at(rows, self.s)
        x = xy[:, 0] - np.sin(h) * off
        y = xy[:, 1] + np.cos(h) * off
        return np.stack([x, y, wrap_angle(h + np.arctan(slope))], -1)

    def project_all(self, poses: np.ndarray) -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Project every actor onto every actor's path near its station.

        :param poses: [N, 3] current poses.
        :return: station [N, N] (of j on i's path), lateral [N, N], relative heading [N, N],
            in_window [N, N] (False where j is outside the searched part of i's path).
        """
        n = self.n
        k0 = np.clip(np.floor(self.s).astype(np.int64) - WINDOW_BEHIND, 0, None)  # ~1 sample per metre
        k0 = np.minimum(k0, self.pts.shape[1] - (WINDOW_AHEAD + WINDOW_BEHIND))
        win = k0[:, None] + np.arange(WINDOW_AHEAD + WINDOW_BEHIND)[None, :]  # [N, K]
        rows = np.arange(n)[:, None]
        wp, wh, ws = self.pts[rows, win], self.hdg[rows, win], self.sta[rows, win]  # [N, K, 2], [N, K]
        query = np.broadcast_to(poses[None, :, :2], (n, n, 2))
        station, lateral, h, best = project_onto_samples(wp, wh, ws, query)  # [N, N] each
        rel_heading = poses[None, :, 2] - h
        k_last = WINDOW_AHEAD + WINDOW_BEHIND - 1
        in_window = (best > 0) & (best < k_last) | ((best == 0) & (k0[:, None] == 0))
        return station, lateral, rel_heading, in_window

    # --------------------------------------------------------------- rules
    def _rank(self, i: int, zone_start: float) -> int:
        spec = self.specs[i]
        if self.is_ped[i]:
            # hesitant pedestrians wait for vehicles; the others use their right of way
            return 100 if spec.personality.assertiveness >= 0.3 else -1
        return _movement_rank(spec.path, zone_start)

    def _light(self, lane_id: str, step: int) -> int:
        status = self.lights.get(lane_id)
        return int(TrafficLightStatus.UNKNOWN) if status is None else int(status[step])

    def _front(self, i: int) -> float:
        return self._fronts[i]

    def _desired_speed(self, i: int, step: int) -> float:
        if self._v_des_step != step:
            self._v_des = self._desired_speeds(step)
            self._v_des_step = step
        return float(self._v_des[i])

    def _desired_speeds(self, step: int) -> np.ndarray:
        """[N] desired speed of every actor at its current station: limit x style, curves, schedule."""
        k = self._sample_index(self.s)
        rows = np.arange(self.n)
        limit = self.limit[rows, k]
        v = np.minimum(limit * self.speed_factor, self.curve[rows, k])
        for i, spec in enumerate(self.specs):
            factors = [factor for start, factor in spec.speed_schedule if step >= start]
            if factors:
                v[i] = min(v[i], limit[i] * factors[-1])
        return v

    def _sample_index(self, s: np.ndarray) -> np.ndarray:
        """[N] index of the path sample at or before each actor's station (samples ~1 m apart)."""
        if self._k_cache is not None and self._k_cache[0] is s:
            return self._k_cache[1]
        rows = np.arange(self.n)
        k = np.clip(np.floor(s).astype(np.int64), 0, self.num_pts - 2)
        for _ in range(2):
            k = np.where((self.sta[rows, k + 1] <= s) & (k < self.num_pts - 2), k + 1, k)
            k = np.where((self.sta[rows, k] > s) & (k > 0), k - 1, k)
        self._k_cache = (s, k)
        return k

    def _eta(self, j: int, distance: float, step: int) -> float:
        if distance <= 0.0:
            return 0.0
        if self.specs[j].depart_step > step:
            return np.inf
        return (_travel_time(distance, self.v[j], self.accel_max[j], max(self._desired_speed(j, step), 0.5)))

    def _committed(self, i: int, distance: float) -> bool:
        return distance < 0.0 or (self.v[i] > 1.0 and self.v[i] ** 2 / (2.0 * HARD_DECEL) > distance)

    def _stop_rules(self, i: int, step: int, add) -> None:
        """Red / yellow lights and stop signs along the path."""
        front = self._front(i)
        for c in self.specs[i].path.controls:
            dist = c.station - STOP_MARGIN - front
            if dist < -0.3 or dist > 120.0:
                continue
            stop = False
            if c.kind == "traffic_light":
                status = self._light(c.lane_id, step)
                if status == TrafficLightStatus.RED:
                    stop = dist > -0.3 and not (self.v[i] > 1.0 and self.v[i] ** 2 / (2.0 * HARD_DECEL) > dist)
                elif status == TrafficLightStatus.YELLOW:
                    stop = self.v[i] ** 2 / (2.0 * YELLOW_DECEL) < dist
            else:
                key = (i, c.lane_id)
                if self.stop_count.get(key, 0) < STOP_SIGN_WAIT:
                    stop = True
                    if dist < 2.5 and self.v[i] < 0.3:
                        self.stop_count[key] = self.stop_count.get(key, 0) + 1
                        self.arrival.setdefault(key, step)
            if stop:
                add(dist, 0.0)
                self.held_station[i] = min(self.held_station[i], c.station)
                self.light_stop_steps[i] += 1
                return

    def _arrival_key(self, i: int, zone_start: float, step: int) -> float:
        """Time at which i claims the zone (earlier wins), arrival bias included."""
        path = self.specs[i].path
        stops = [c for c in path.controls if c.kind == "stop_sign" and c.station <= zone_start + 1.0]
        if stops:
            c = stops[-1]
            if (i, c.lane_id) in self.arrival:
                return self.arrival[(i, c.lane_id)] * DT - self.specs[i].personality.order_bias
            key = step * DT + self._eta(i, c.station - self._front(i), step) + STOP_SIGN_WAIT * DT
        else:
            key = step * DT + self._eta(i, zone_start - self._front(i), step)
        return key - self.specs[i].personality.order_bias

    def _conflict_rules(self, i: int, step: int, add) -> None:
        """Yield or go at every conflict zone ahead of actor i."""
        front, rear = self._front(i), float(self.s[i] - self.length[i] / 2.0)
        for j in self.partners[i]:
            zones = self.zones[(i, j)]
            if not self.active[j]:
                continue
            front_j, rear_j = self._front(j), float(self.s[j] - self.length[j] / 2.0)
            for k, z in enumerate(zones):
                dist_i, dist_j = z.start_a - front, z.start_b - front_j
                if rear > z.end_a or rear_j > z.end_b or dist_i > 90.0:
                    continue
                if dist_i < 0.0 and z.kind == "cross":
                    continue  # inside the zone: clear it
                rank_i, rank_j = self.ranks[(i, j, k)], self.ranks[(j, i, k)]
                if rank_i != rank_j:
                    i_first = rank_i > rank_j
                else:
                    key = (min(i, j), max(i, j), k)
                    if key in self.order:
                        i_first = self.order[key] == i
                    else:
                        ki, kj = self._arrival_key(i, z.start_a, step), self._arrival_key(j, z.start_b, step)
                        i_first = (ki, i) < (kj, j)
                        if dist_i < ORDER_LOCK_DISTANCE and dist_j < ORDER_LOCK_DISTANCE:
                            self.order[key] = i if i_first else j
                yield_now = False
                if i_first:
                    # give way to an actor that can no longer stop, or took its gap, and gets there first
                    other_going = self.going.get((j, i, k), False) and self.v[j] > 0.5
                    if (other_going or self._committed(j, dist_j)) and not self._committed(i, dist_i):
                        yield_now = self._eta(j, dist_j, step) <= self._eta(i, dist_i, step) + 0.5
                else:
                    if self._committed(i, dist_i) or self.held_prev[j] <= z.start_b or self.yield_prev[j, i]:
                        yield_now = False
                    else:
                        exit_i = (z.end_a if z.kind == "cross" else z.start_a) - rear
                        t_clear = (_travel_time(exit_i, self.v[i], self.accel_max[i], max(self._desired_speed(i, step), 0.5)))
                        if self.specs[i].depart_step > step:
                            t_clear += (self.specs[i].depart_step - step) * DT
                        eta_j = self._eta(j, dist_j, step)
                        margin = self.specs[i].personality.accepted_gap
                        if self.going.get((i, j, k), False) and self.v[i] > 3.0:
                            margin = 0.0  # hysteresis: once under way, only abort for a real clash
                        yield_now = eta_j <= t_clear + margin
                        self.going[(i, j, k)] = not yield_now
                if not yield_now:
                    continue
                self.yielded[i, j] += 1
                self.yielding_to[i, j] = True
                shadow_gap = dist_i - dist_j - self.length[j]
                if z.kind == "merge" and shadow_gap > 0.0:
                    # j is nearer the merge: follow its image on our path (zipper)
                    add(shadow_gap, float(self.v[j]))
                else:
                    # crossing, or j still farther from the merge than we are: wait before the zone
                    add(dist_i - STOP_MARGIN, 0.0)
                    self.held_station[i] = min(self.held_station[i], z.start_a)
                break

    def _gap_clear(
        self, i: int, target: float, horizon: float, proj: Tuple[np.ndarray, ...], ignore: Sequence[int], step: int
    ) -> Tuple[bool, List[int]]:
        """Constant-velocity check that the corridor at lateral ``target`` stays clear of actor i.

        :return: (clear, rows of the actors behind i in that corridor).
        """
        station, lateral, rel_h, in_win = proj
        times = np.arange(0.0, horizon + 1e-9, PREDICTION_STEP)
        v_d = max(self._desired_speed(i, step), 0.5)
        t_acc = np.clip((v_d - self.v[i]) / self.accel_max[i], 0.0, None)
        ta = np.minimum(times, t_acc)
        v_i = np.minimum(self.v[i] + self.accel_max[i] * ta, v_d)
        s_i = self.s[i] + self.v[i] * ta + 0.5 * self.accel_max[i] * ta**2 + v_d * (times - ta)
        # impatience: the longer it has waited for its manoeuvre, the smaller the gap it accepts
        waited = max(step - self.wait_since[i], 0) * DT if self.wait_since[i] >= 0 else 0.0
        tau = self.specs[i].personality.lane_change_gap * max(IMPATIENCE_FLOOR, 1.0 - waited / IMPATIENCE_TIME)
        behind: List[int] = []
        clear = True
        for j in range(self.n):
            if j == i or not self.active[j] or j in ignore or not in_win[i, j]:
                continue
            ext_lat = np.abs(np.sin(rel_h[i, j])) * self.length[j] + np.abs(np.cos(rel_h[i, j])) * self.width[j]
            if abs(lateral[i, j] - target) > (self.width[i] + ext_lat) / 2.0 + OCCUPANCY_MARGIN:
                continue
            v_par = float(np.cos(rel_h[i, j]) * self.v[j])
            s_j = station[i, j] + v_par * times
            half = (self.length[i] + self.length[j]) / 2.0
            ahead = station[i, j] >= self.s[i]
            if ahead:
                ok = np.all(s_j - s_i - half >= self.min_gap[i] * 0.5 + v_i * tau)
            else:
                behind.append(j)
                ok = np.all(s_i - s_j - half >= self.min_gap[i] * 0.5 + max(v_par, 0.0) * tau)
            clear = clear and bool(ok)
        return clear, behind

    def _add_blend(self, i: int, delta: float, distance: float) -> None:
        slot = 0 if self.blend_dd[i, 0] == 0.0 else 1
        self.blend_s0[i, slot], self.blend_ds[i, slot], self.blend_dd[i, slot] = self.s[i], distance, delta

    def _maneuver(self, i: int, step: int, proj, add) -> None:
        """Start / continue the actor's lateral manoeuvre; adds the constraints of waiting for it."""
        m = self.specs[i].maneuver
        self.signalling[i] = False
        if m is None or self.maneuver_phase[i] == 2 or step < m.earliest_step:
            return
        v_blend = max(self.v[i], 3.0)
        if m.kind == "lane_change":
            dist_blend = max(v_blend * LANE_CHANGE_TIME, MIN_BLEND_DISTANCE)
            if m.lane_end_station is not None:
                # finish the blend before the start lane ends
                dist_blend = float(np.clip(m.lane_end_station - self._front(i) - 1.0, MIN_BLEND_DISTANCE * 0.8, dist_blend))
            horizon = dist_blend / v_blend + 1.5
            clear, behind = self._gap_clear(i, m.target_offset, horizon, proj, (), step)
            if clear:
                current = self.start_offset[i] + self.blend_dd[i].sum()
                self._add_blend(i, m.target_offset - current, dist_blend)
                self.maneuver_phase[i], self.maneuver_step[i] = 2, step
                return
            self.signalling[i] = True
            self.signal_followers[i] = behind
            if self.wait_since[i] < 0:
                self.wait_since[i] = step
            if m.lane_end_station is not None:
                add(m.lane_end_station - PASS_WAIT_GAP - self._front(i) + self.min_gap[i], 0.0)
            return
        o = self.id_index.get(m.obstacle_id)
        if o is None or not self.active[o]:
            return
        if self.maneuver_phase[i] == 1:
            # back to the lane once the rear has cleared the obstacle's front
            # (plus a time headway to a moving obstacle, so the cut back in front of it leaves it room)
            if self.s[i] - self.length[i] / 2.0 > self._front(o) + PASS_RETURN_GAP + PASS_RETURN_HEADWAY * self.v[o]:
                self._add_blend(i, -m.target_offset, max(v_blend * LANE_CHANGE_TIME, MIN_BLEND_DISTANCE))
                self.maneuver_phase[i] = 2
            return
        gap = float(self.s[o] - self.length[o] / 2.0 - self._front(i))
        if gap > 45.0 or gap < -1.0:
            return
        v_d = max(self._desired_speed(i, step), 0.5)
        rel_speed = v_d - self.v[o]
        if rel_speed < 1.0:
            return  # not worth passing
        dist_out = max(v_blend * LANE_CHANGE_TIME, MIN_BLEND_DISTANCE)
        standing = self.static[o] or self.v[o] < 0.5
        if standing:
            # clear a standing obstacle laterally before reaching it
            dist_out = float(np.clip(gap, MIN_BLEND_DISTANCE * 0.8, dist_out))
        dist_back = max(v_d * LANE_CHANGE_TIME, MIN_BLEND_DISTANCE)
        pass_distance = gap + self.length[o] + self.length[i] + PASS_RETURN_GAP + PASS_RETURN_HEADWAY * self.v[o] + 0.7 * dist_back
        horizon = (_travel_time(pass_distance, self.v[i], self.accel_max[i], v_d)) * max(
            1.0, v_d / rel_speed
        ) if self.v[o] > 0.5 else (_travel_time(pass_distance, self.v[i], self.accel_max[i], v_d))
        horizon += self.specs[i].personality.accepted_gap
        clear, _ = self._gap_clear(i, m.target_offset, horizon, proj, (o,), step)
        if clear and (gap >= MIN_BLEND_DISTANCE * 0.8 or not standing):
            self._add_blend(i, m.target_offset, dist_out)
            self.maneuver_phase[i], self.maneuver_step[i] = 1, step
        elif standing:
            add(gap - PASS_WAIT_GAP + self.min_gap[i], 0.0)

    # --------------------------------------------------------------- main loop
    def run(self) -> SimulationResult:
        n, t = self.n, self.t
        poses_out = np.zeros((n, t, 3))
        vel_out = np.zeros((n, t, 2))
        speed_out = np.zeros((n, t))
        station_out = np.zeros((n, t))
        offset_out = np.zeros((n, t))
        valid_out = np.zeros((n, t), dtype=bool)
        for step in range(t):
            self._spawn(step)
            poses = self.poses()
            rows = np.arange(n)
            off, _ = self.offset_at(rows, self.s)
            act = self.active
            poses_out[act, step] = poses[act]
            vel_out[act, step] = self.v[act, None] * np.stack([np.cos(poses[act, 2]), np.sin(poses[act, 2])], -1)
            speed_out[act, step], station_out[act, step], offset_out[act, step] = self.v[act], self.s[act], off[act]
            valid_out[act, step] = True
            if step == t - 1:
                break
            self._advance(step, poses)
        return SimulationResult(
            ids=[s.id for s in self.specs],
            poses=poses_out,
            velocities=vel_out,
            speeds=speed_out,
            stations=station_out,
            offsets=offset_out,
            valid=valid_out,
            zones=self.zones,
            yielded=self.yielded,
            cooperated=self.cooperated,
            maneuver_step=self.maneuver_step,
            light_stop_steps=self.light_stop_steps,
        )

    def _spawn(self, step: int) -> None:
        poses = None
        for i, spec in enumerate(self.specs):
            if self.active[i] or self.done[i] or step < spec.spawn_step:
                continue
            if step > 0:
                poses = self.poses() if poses is None else poses
                start = spec.path.pose_at(spec.start_station, spec.start_offset)
                d = np.linalg.norm(poses[self.active, :2] - start[:2], axis=-1)
                if np.any(d < (self.length[i] + self.length[self.active]) / 2.0 + 3.0 + spec.start_speed * 1.0):
                    continue  # the entry is occupied: arrive a little later
            self.active[i] = True

    def _advance(self, step: int, poses: np.ndarray) -> None:
        n = self.n
        self._fronts = (self.s + self.length / 2.0).tolist()  # python floats for the rule loops
        proj = self.project_all(poses)
        station, lateral, rel_h, in_win = proj
        gaps: List[List[float]] = [[] for _ in range(n)]
        lead_v: List[List[float]] = [[] for _ in range(n)]
        # occupancy leaders, vectorised over all pairs
        off_at, _ = self.offset_at(np.arange(n)[:, None].repeat(n, 1), station)  # [N, N] my offset at j's station
        ext_lat = np.abs(np.sin(rel_h)) * self.length[None, :] + np.abs(np.cos(rel_h)) * self.width[None, :]
        ext_lon = np.abs(np.cos(rel_h)) * self.length[None, :] + np.abs(np.sin(rel_h)) * self.width[None, :]
        half_lat = (self.width[:, None] + ext_lat) / 2.0 + OCCUPANCY_MARGIN
        overlap = np.abs(lateral - off_at) < half_lat
        # right next to us, our present offset matters too (we may still be moving across)
        off_now, _ = self.offset_at(np.arange(n), self.s)
        near = station - self.s[:, None] < (self.length[:, None] + ext_lon) / 2.0 + 2.0
        overlap |= near & (np.abs(lateral - off_now[:, None]) < half_lat)
        # an actor moving across claims its target lane from the start of its blend
        claim = (self.start_offset + self.blend_dd.sum(1)) - off_now  # [N] remaining lateral move
        overlap |= (claim != 0.0)[None, :] & (np.abs(lateral + claim[None, :] - off_at) < half_lat)
        ahead = station > self.s[:, None]
        cand = overlap & ahead & in_win & self.active[None, :] & self.active[:, None] & ~np.eye(n, dtype=bool)
        gap_occ = np.where(cand, station - self.s[:, None] - self.length[:, None] / 2.0 - ext_lon / 2.0, np.inf)
        lead = np.argmin(gap_occ, axis=1)
        self.yield_prev, self.held_prev = self.yielding_to.copy(), self.held_station.copy()
        self.yielding_to[:] = False
        self.held_station[:] = np.inf
        for i in range(n):
            if not self.active[i] or self.static[i]:
                continue
            if np.isfinite(gap_occ[i, lead[i]]):
                j = lead[i]
                gaps[i].append(max(float(gap_occ[i, j]), 0.05))
                lead_v[i].append(float(np.cos(rel_h[i, j]) * self.v[j]))

            def add(gap: float, v_lead: float, _i: int = i) -> None:
                gaps[_i].append(max(gap, 0.05))
                lead_v[_i].append(v_lead)

            self._stop_rules(i, step, add)
            self._conflict_rules(i, step, add)
            self._maneuver(i, step, proj, add)
        # polite followers open a gap for signalling neighbours ahead of them
        for i in np.flatnonzero(self.signalling):
            for j in self.signal_followers.get(int(i), []):
                if self.specs[j].personality.politeness <= 0.5 or not in_win[j, i]:
                    continue
                g = float(station[j, i] - self.s[j] - (self.length[i] + self.length[j]) / 2.0)
                if 0.0 < g < SIGNAL_DISTANCE:
                    gaps[j].append(g)
                    lead_v[j].append(float(self.v[i]))
                    self.cooperated[j, i] += 1
        width = max(1, max(len(g) for g in gaps))
        gap_arr = np.full((n, width), np.inf)
        lv_arr = np.zeros((n, width))
        for i in range(n):
            gap_arr[i, : len(gaps[i])] = gaps[i]
            lv_arr[i, : len(lead_v[i])] = lead_v[i]
        target = np.where(self.active, np.array([self._desired_speed(i, step) for i in range(n)]), 1.0)
        acc = idm_acceleration(
            self.v[:, None],
            gap_arr,
            lv_arr,
            np.maximum(target, 0.1)[:, None],
            self.min_gap[:, None],
            self.headway[:, None],
            self.accel_max[:, None],
            self.decel_max[:, None],
        ).min(axis=1)
        # IDM is clipped at the comfortable deceleration; where that cannot avoid reaching a
        # leader or stop point, brake as hard as needed (up to HARD_DECEL)
        closing = np.maximum(self.v[:, None] - lv_arr, 0.0)
        need = np.where(np.isfinite(gap_arr), closing**2 / (2.0 * np.maximum(gap_arr, 0.1)), 0.0).max(axis=1)
        acc = np.where(need > self.decel_max, np.minimum(acc, -np.minimum(need, HARD_DECEL)), acc)
        # standing actors (not yet departed, told to stop) brake to rest instead of creeping
        hold = np.array([self.specs[i].depart_step > step for i in range(n)]) | (target < 0.3)
        acc = np.where(hold, -np.minimum(self.decel_max, self.v / DT), acc)
        acc = np.where(self.static | ~self.active, 0.0, acc)
        new_s, new_v = idm_step(self.s, self.v, acc, DT)
        move = self.active & ~self.static
        self.s = np.where(move, new_s, self.s)
        self.v = np.where(move, new_v, self.v)
        # leave the scene past the end of the path
        for i in range(n):
            if self.active[i] and self.s[i] - self.length[i] / 2.0 > self.specs[i].path.length:
                self.active[i], self.done[i] = False, True


def simulate(specs: Sequence[ActorSpec], num_steps: int, light_status: Optional[Dict[str, np.ndarray]] = None) -> SimulationResult:
    """Simulate actors jointly.

    :param specs: the actors (at least one).
    :param num_steps: T, steps to record (the first is the initial state).
    :param light_status: lane connector id -> [T] TrafficLightStatus values.
    :return: trajectories and interaction records.
    """
    if not specs:
        raise ValueError("simulate needs at least one actor")
    if num_steps < 1:
        raise ValueError(f"num_steps must be >= 1, got {num_steps}")
    for lid, status in (light_status or {}).items():
        if len(status) < num_steps:
            raise ValueError(f"traffic light status of '{lid}' spans {len(status)} steps, need {num_steps}")
    return _Simulation(specs, num_steps, dict(light_status or {})).run()
