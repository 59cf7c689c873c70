"""The driver's joint state of all actors: padded path arrays, stations, speeds, lateral blends,
conflict zones between their paths, and the geometry read from them (poses, projections onto each
other's paths, desired speeds). The rule mixins (``right_of_way.py``, ``lane_changes.py``) and the
step loop (``driver.py``) build on it."""

from __future__ import annotations

import math
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from betop_planner.common.geometry import wrap_angle
from betop_planner.common.state import AgentType, TrafficLightStatus
from betop_planner.scenarios.actors import ActorSpec
from betop_planner.scenarios.conflicts import ConflictZone, find_conflicts
from betop_planner.scenarios.driver_params import CONFLICT_MARGIN, WINDOW_AHEAD, WINDOW_BEHIND
from betop_planner.scenarios.paths import project_onto_samples

BLEND_SLOTS = 3
RECOVERY_SLOT = 2


def smoothstep(x: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Quintic smoothstep and its derivative, clamped to [0, 1]."""
    x = np.clip(x, 0.0, 1.0)
    return x**3 * (10.0 - 15.0 * x + 6.0 * x**2), 30.0 * x**2 * (1.0 - x) ** 2


def travel_time(distance: float, speed: float, accel: float, v_max: float) -> float:
    """Time to cover a distance from a speed, accelerating at ``accel`` up to ``v_max``."""
    distance = max(distance, 0.0)
    v0 = min(speed, v_max)
    t_acc = max(v_max - v0, 0.0) / accel
    d_acc = v0 * t_acc + 0.5 * accel * t_acc * t_acc
    if distance <= d_acc:
        return (-v0 + math.sqrt(v0 * v0 + 2.0 * accel * distance)) / accel
    return t_acc + (distance - d_acc) / max(v_max, 1e-3)


class ActorState:
    """Joint state of all actors and its geometry (internal to the driver).

    :param specs: the actors.
    :param num_steps: T, steps to simulate.
    :param light_status: lane connector id -> [T] TrafficLightStatus values.
    """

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
        # lateral blends: slots 0 and 1 for the manoeuvres (a pass's way out and back), slot 2 for
        # the way back to the lane of an actor handed back after being driven from outside
        self.blend_s0 = np.zeros((n, BLEND_SLOTS))
        self.blend_ds = np.ones((n, BLEND_SLOTS))
        self.blend_dd = np.zeros((n, BLEND_SLOTS))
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

    # --------------------------------------------------------------- geometry of the state
    def offset_at(self, rows: np.ndarray, stations: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """Lateral offset and its slope of actors ``rows`` at ``stations`` (broadcast)."""
        if not self.blend_dd.any():  # nobody has started a manoeuvre yet
            off = np.broadcast_to(self.start_offset[rows], np.shape(stations)).astype(np.float64)
            return off, np.zeros_like(off)
        x = (stations[..., None] - self.blend_s0[rows]) / self.blend_ds[rows]
        f, df = smoothstep(x)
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

    # --------------------------------------------------------------- state lookups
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
