"""The driver's longitudinal rules: red / yellow lights and stop signs on an actor's path, and
yield-or-go at the conflict zones it shares with others (rank from the rules, ties by arrival order)."""

from __future__ import annotations

from typing import Dict, Sequence, Tuple

import numpy as np

from betop_planner.common.state import DT, TrafficLightStatus
from betop_planner.scenarios.actors import ActorSpec
from betop_planner.scenarios.driver_params import HARD_DECEL, ORDER_LOCK_DISTANCE, STOP_MARGIN, STOP_SIGN_WAIT, YELLOW_DECEL
from betop_planner.scenarios.driver_state import ActorState, travel_time
from betop_planner.scenarios.paths import ActorPath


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


class RightOfWayRules(ActorState):
    """Stop rules and conflict-zone rules over :class:`ActorState` (internal to the driver)."""

    def __init__(self, specs: Sequence[ActorSpec], num_steps: int, light_status: Dict[str, np.ndarray]) -> None:
        super().__init__(specs, num_steps, light_status)
        # each actor's rank at each of its zones, fixed by the rules (the paths do not change)
        self.ranks: Dict[Tuple[int, int, int], int] = {}
        for (i, j), zs in self.zones.items():
            for k, z in enumerate(zs):
                self.ranks[(i, j, k)] = self._rank(i, z.start_a)

    def _rank(self, i: int, zone_start: float) -> int:
        spec = self.specs[i]
        if self.is_ped[i]:
            # hesitant pedestrians wait for vehicles; the others use their right of way
            return 100 if spec.personality.assertiveness >= 0.3 else -1
        return _movement_rank(spec.path, zone_start)

    def _eta(self, j: int, distance: float, step: int) -> float:
        if distance <= 0.0:
            return 0.0
        if self.specs[j].depart_step > step:
            return np.inf
        return travel_time(distance, self.v[j], self.accel_max[j], max(self._desired_speed(j, step), 0.5))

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
                        t_clear = travel_time(exit_i, self.v[i], self.accel_max[i], max(self._desired_speed(i, step), 0.5))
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
