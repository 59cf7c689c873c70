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

The parts: actor specs and the result (``actors.py``), the joint state and its geometry
(``driver_state.py``), lights / stop signs / conflict zones (``right_of_way.py``), lane changes
and passing (``lane_changes.py``), tuning constants (``driver_params.py``); this module runs the
step loop.
"""

from __future__ import annotations

from typing import Dict, List, Optional, Sequence

import numpy as np

from betop_planner.common.idm import idm_acceleration, idm_step
from betop_planner.common.state import DT
from betop_planner.scenarios.actors import ActorSpec, SimulationResult
from betop_planner.scenarios.driver_params import (
    EXTERNAL_WAIT_DISTANCE,
    EXTERNAL_WAIT_SPEED,
    HARD_DECEL,
    LANE_CHANGE_TIME,
    MIN_BLEND_DISTANCE,
    OCCUPANCY_MARGIN,
    SIGNAL_DISTANCE,
    WINDOW_AHEAD,
    WINDOW_BEHIND,
)
from betop_planner.scenarios.driver_state import RECOVERY_SLOT
from betop_planner.scenarios.lane_changes import LateralManeuvers
from betop_planner.scenarios.paths import project_onto_samples
from betop_planner.scenarios.right_of_way import RightOfWayRules


# ------------------------------------------------------------------------------------- simulation
class _Simulation(RightOfWayRules, LateralManeuvers):
    """Joint step-by-step simulation of all actors (internal; use :func:`simulate_actors`)."""

    # --------------------------------------------------------------- main loop
    def run(self) -> SimulationResult:
        self._begin()
        for step in range(self.t):
            self._enter(step)
            if step == self.t - 1:
                break
            self._leave()
        return self.result()

    def _begin(self) -> None:
        """Allocate the recorded trajectories (before the first step)."""
        n, t = self.n, self.t
        self.poses_out = np.zeros((n, t, 3))
        self.vel_out = np.zeros((n, t, 2))
        self.speed_out = np.zeros((n, t))
        self.station_out = np.zeros((n, t))
        self.offset_out = np.zeros((n, t))
        self.valid_out = np.zeros((n, t), dtype=bool)
        self.step_now = -1
        # the actor whose motion comes from outside (the simulated ego in closed loop), none by default
        self.external: Optional[int] = None

    def _enter(self, step: int) -> None:
        """Arrive at ``step``: spawn the actors due and record everyone's state."""
        self._spawn(step)
        poses = self.poses()
        rows = np.arange(self.n)
        off, _ = self.offset_at(rows, self.s)
        act = self.active
        self.poses_out[act, step] = poses[act]
        self.vel_out[act, step] = self.v[act, None] * np.stack([np.cos(poses[act, 2]), np.sin(poses[act, 2])], -1)
        self.speed_out[act, step], self.station_out[act, step], self.offset_out[act, step] = self.v[act], self.s[act], off[act]
        self.valid_out[act, step] = True
        self.step_now, self.poses_now = step, poses

    def _leave(self) -> None:
        """Advance every actor from the present step to the next (rules, then IDM)."""
        self._advance(self.step_now, self.poses_now)

    def result(self) -> SimulationResult:
        """:return: the recorded trajectories and interaction records so far."""
        return SimulationResult(
            ids=[s.id for s in self.specs],
            poses=self.poses_out,
            velocities=self.vel_out,
            speeds=self.speed_out,
            stations=self.station_out,
            offsets=self.offset_out,
            valid=self.valid_out,
            zones=self.zones,
            yielded=self.yielded,
            cooperated=self.cooperated,
            maneuver_step=self.maneuver_step,
            light_stop_steps=self.light_stop_steps,
        )

    def _external_intent(self, step: int) -> None:
        """What the others read of the externally driven actor's intent comes from how it moves
        (its own rules are not run): it waits for a partner at a conflict zone when it is nearly
        stopped (below ``EXTERNAL_WAIT_SPEED``) within ``EXTERNAL_WAIT_DISTANCE`` before that zone,
        and goes otherwise; it never signals a lane change (it has no indicator), so nobody opens
        a gap for it. The others read these the way they read any actor's: ``going`` now,
        ``yielding_to`` and ``held_station`` one step later."""
        assert self.external is not None  # called only when set
        e = int(self.external)
        front, rear = float(self.s[e] + self.length[e] / 2.0), float(self.s[e] - self.length[e] / 2.0)
        waiting = bool(self.v[e] < EXTERNAL_WAIT_SPEED)
        self.signalling[e] = False
        for j in self.partners[e]:
            for k, z in enumerate(self.zones[(e, j)]):
                distance = z.start_a - front
                if rear > z.end_a:
                    continue  # behind it: the zone is cleared
                held = waiting and 0.0 < distance < EXTERNAL_WAIT_DISTANCE
                self.going[(e, j, k)] = not held
                if held:
                    self.yielding_to[e, j] = True
                    self.held_station[e] = min(self.held_station[e], z.start_a)

    def drive_externally(self, index: int, centre_pose: np.ndarray, speed: float) -> None:
        """Put actor ``index`` where something outside the driver moved it, for the coming step.

        Its station and lateral offset come from projecting its box centre onto its reference
        path near its present station (no lane-change blend left: its offset is wherever it is),
        its speed is the given one; its recorded state at the present step is replaced, and the
        others see its true pose. From now on its own rules are not run (see :meth:`_external_intent`).

        :param index: the actor's row (the ego expert's, in closed loop).
        :param centre_pose: [3] its box-centre pose (x, y, heading).
        :param speed: [m/s] its speed along its heading.
        """
        step, i = self.step_now, int(index)
        if step < 0:
            raise ValueError("drive_externally needs a present step: enter one first")
        pose = np.asarray(centre_pose, dtype=np.float64).reshape(3)
        k0 = int(np.clip(np.floor(self.s[i]) - WINDOW_BEHIND, 0, self.pts.shape[1] - (WINDOW_AHEAD + WINDOW_BEHIND)))
        win = slice(k0, k0 + WINDOW_AHEAD + WINDOW_BEHIND)
        station, lateral, _, _ = project_onto_samples(
            self.pts[i : i + 1, win], self.hdg[i : i + 1, win], self.sta[i : i + 1, win], pose[None, None, :2]
        )
        self.external = i
        s, v = self.s.copy(), self.v.copy()  # new arrays: the sample-index cache is keyed on identity
        s[i], v[i] = float(station[0, 0]), max(float(speed), 0.0)
        self.s, self.v = s, v
        self.start_offset[i] = float(lateral[0, 0])
        self.blend_dd[i] = 0.0
        poses = self.poses()
        poses[i] = pose
        self.poses_now = poses
        self.poses_out[i, step] = pose
        self.vel_out[i, step] = v[i] * np.array([np.cos(pose[2]), np.sin(pose[2])])
        self.speed_out[i, step], self.station_out[i, step], self.offset_out[i, step] = v[i], s[i], lateral[0, 0]

    def hand_back(self) -> None:
        """Give the externally driven actor back to its own rules from where it is now.

        Its lateral offset blends back to the nearer of its lane (offset 0) and the target of a
        manoeuvre it has under way (a lane change not yet started, or a pass on its way out), over
        the distance a lane change takes at its speed; a manoeuvre whose target it takes is done.
        From the next step its rules drive it again, the others see it as any actor.
        """
        if self.external is None:
            raise ValueError("hand_back needs an actor driven from outside (drive_externally first)")
        i, self.external = int(self.external), None
        current = float(self.start_offset[i] + self.blend_dd[i].sum())
        m = self.specs[i].maneuver
        pending = m is not None and ((m.kind == "lane_change" and self.maneuver_phase[i] != 2) or (m.kind == "pass" and self.maneuver_phase[i] == 1))
        target = 0.0
        if pending and abs(m.target_offset - current) < abs(current):  # type: ignore[union-attr]
            target = float(m.target_offset)  # type: ignore[union-attr]
            if m.kind == "lane_change":  # type: ignore[union-attr]
                self.maneuver_phase[i] = 2
        elif pending and m.kind == "pass":  # type: ignore[union-attr]
            self.maneuver_phase[i] = 2  # back in its lane: the pass is over
        distance = max(max(float(self.v[i]), 3.0) * LANE_CHANGE_TIME, MIN_BLEND_DISTANCE)
        self.blend_s0[i, RECOVERY_SLOT] = self.s[i]
        self.blend_ds[i, RECOVERY_SLOT] = distance
        self.blend_dd[i, RECOVERY_SLOT] = target - current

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
            # the externally driven actor's own rules are not run: its motion comes from outside,
            # and what the others read of its intent comes from that motion (_external_intent)
            if not self.active[i] or self.static[i] or i == self.external:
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
        if self.external is not None:
            self._external_intent(step)
        # polite followers open a gap for signalling neighbours ahead of them
        for i in np.flatnonzero(self.signalling).tolist():  # python ints, as i is in the loops above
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


class SteppedDriver:
    """The driver one step at a time, with one actor (the simulated ego) optionally moved from outside.

    Without :meth:`drive_externally` it reproduces :func:`simulate_actors` exactly: the same
    arithmetic in the same order. With it, the other actors react to that actor's true state by
    the same rules and personalities that made the log.

    :param specs: the actors (at least one).
    :param num_steps: T, steps that can be recorded.
    :param light_status: lane connector id -> [T] TrafficLightStatus values.
    """

    def __init__(self, specs: Sequence[ActorSpec], num_steps: int, light_status: Optional[Dict[str, np.ndarray]] = None) -> None:
        _check_simulation(specs, num_steps, light_status)
        self._sim = _Simulation(specs, num_steps, dict(light_status or {}))
        self._sim._begin()
        self._sim._enter(0)

    @property
    def step(self) -> int:
        """:return: the present step."""
        return self._sim.step_now

    def index(self, actor_id: str) -> int:
        """:param actor_id: an actor's id. :return: its row."""
        return self._sim.id_index[actor_id]

    def drive_externally(self, index: int, centre_pose: np.ndarray, speed: float) -> None:
        """:param index: actor row. :param centre_pose: [3] its box-centre pose now.
        :param speed: [m/s] its speed now. See :meth:`_Simulation.drive_externally`."""
        self._sim.drive_externally(index, centre_pose, speed)

    def hand_back(self) -> None:
        """Let the externally driven actor's own rules drive it again (see :meth:`_Simulation.hand_back`)."""
        self._sim.hand_back()

    def advance(self) -> None:
        """Move everyone to the next step and record it."""
        if self._sim.step_now >= self._sim.t - 1:
            raise ValueError(f"the driver was built for {self._sim.t} steps; it cannot go past the last")
        self._sim._leave()
        self._sim._enter(self._sim.step_now + 1)

    def result(self) -> SimulationResult:
        """:return: the trajectories recorded so far (later steps invalid) and the interaction records."""
        return self._sim.result()


def _check_simulation(specs: Sequence[ActorSpec], num_steps: int, light_status: Optional[Dict[str, np.ndarray]]) -> None:
    if not specs:
        raise ValueError("simulate needs at least one actor")
    if num_steps < 1:
        raise ValueError(f"num_steps must be >= 1, got {num_steps}")
    for lid, status in (light_status or {}).items():
        if len(status) < num_steps:
            raise ValueError(f"traffic light status of '{lid}' spans {len(status)} steps, need {num_steps}")


def simulate_actors(specs: Sequence[ActorSpec], num_steps: int, light_status: Optional[Dict[str, np.ndarray]] = None) -> SimulationResult:
    """Simulate actors jointly.

    :param specs: the actors (at least one).
    :param num_steps: T, steps to record (the first is the initial state).
    :param light_status: lane connector id -> [T] TrafficLightStatus values.
    :return: trajectories and interaction records.
    """
    _check_simulation(specs, num_steps, light_status)
    return _Simulation(specs, num_steps, dict(light_status or {})).run()
