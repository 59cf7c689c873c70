"""The driver's lateral manoeuvres: lane changes and passing, started when a constant-velocity check
finds the target corridor clear, as smooth blends of the lateral offset."""

from __future__ import annotations

from typing import List, Sequence, Tuple

import numpy as np

from betop_planner.common.state import DT
from betop_planner.scenarios.driver_params import (
    IMPATIENCE_FLOOR,
    IMPATIENCE_TIME,
    LANE_CHANGE_TIME,
    MIN_BLEND_DISTANCE,
    OCCUPANCY_MARGIN,
    PASS_RETURN_GAP,
    PASS_RETURN_HEADWAY,
    PASS_WAIT_GAP,
    PREDICTION_STEP,
)
from betop_planner.scenarios.driver_state import ActorState, travel_time


class LateralManeuvers(ActorState):
    """Lane changes and passing over :class:`ActorState` (internal to the driver)."""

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
        assert m.obstacle_id is not None  # a pass names its obstacle (Maneuver checks)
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
        horizon = (
            (travel_time(pass_distance, self.v[i], self.accel_max[i], v_d)) * max(1.0, v_d / rel_speed)
            if self.v[o] > 0.5
            else (travel_time(pass_distance, self.v[i], self.accel_max[i], v_d))
        )
        horizon += self.specs[i].personality.accepted_gap
        clear, _ = self._gap_clear(i, m.target_offset, horizon, proj, (o,), step)
        if clear and (gap >= MIN_BLEND_DISTANCE * 0.8 or not standing):
            self._add_blend(i, m.target_offset, dist_out)
            self.maneuver_phase[i], self.maneuver_step[i] = 1, step
        elif standing:
            add(gap - PASS_WAIT_GAP + self.min_gap[i], 0.0)
