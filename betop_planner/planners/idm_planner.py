"""IDM planner: follow the route centreline, control speed with IDM against what blocks the path.

Behaves like nuPlan's ``IDMPlanner``: the path is the route lane sequence from the lane ego is on;
the leader is the nearest of (agents whose box overlaps the ego-wide corridor ahead, the stop point
of a route connector whose light is RED, the end of the route); agents are frozen at their present
positions (their speed along the path enters the IDM interaction term); one IDM rollout gives
(station, speed) over the horizon, turned into poses along the centreline.

Where it differs from nuPlan, and why:

- the target speed is the speed limit of the lane under ego at each rollout step (nuPlan's TODO),
  falling back to ``target_velocity`` where a lane has none;
- the rollout integrates at the output step (0.1 s) over ``samples x interval`` seconds, so the
  controller gets states at the simulator's step instead of an interpolation of 0.5 s samples;
  the IDM acceleration is still evaluated once per ``idm_update_interval`` (0.5 s, nuPlan's rate)
  and held in between, which keeps a step at a few milliseconds;
  stations advance by the trapezoid of the speeds (nuPlan: forward Euler), so the speeds the
  controller reads off the poses equal the IDM speeds instead of lagging them by a step;
- the rollout never lets the front bumper pass a leader's rear (nuPlan's Euler step can
  overshoot a stopped leader when the gap closes faster than ``decel_max`` allows);
- a red light the front bumper has already passed is ignored (ego is committed to the junction;
  nuPlan would brake inside it);
- a lateral offset of ego from the centreline decays smoothly over
  ``lateral_convergence_distance`` instead of snapping to the centreline at the first step;
- the path is recomputed from the present pose when ego is farther than ``reanchor_distance``
  from it (nuPlan builds it once);
- agents are found by interval tests on their corners projected to the path (exact for a straight
  path, a close approximation on curves) instead of an STRtree of polygons, to stay fast.

Failure handling: when the route is empty, names unknown roadblocks or holds no lane (an empty
map), :meth:`IDMPlanner.initialize` fails with a :class:`~betop_planner.maps.map_model.MapError`;
the guard (:class:`~betop_planner.planners.fallback.GuardedPlanner`) keeps it and every step of the
scenario brakes with the reason (``initialize_failed: ...``) unless ``strict``, which raises it.
At a step, a failure (e.g. no route lane within ``max_route_distance`` of ego) never escapes unless
``strict``: the planner returns a straight braking trajectory at ``decel_max`` and records the
iteration and reason in ``generate_planner_report()["fallbacks"]``.
"""

from __future__ import annotations

import bisect
import math
import numbers
from dataclasses import dataclass
from typing import Dict, Optional, Tuple

import numpy as np

from betop_planner.common.geometry import box_corners, interpolate_polyline, project_points, wrap_angle
from betop_planner.common.idm import idm_acceleration
from betop_planner.common.kinematics import ego_states_from_poses
from betop_planner.common.state import DT, AgentIndex, EgoIndex, TrafficLightStatus
from betop_planner.common.vehicle import PACIFICA, VehicleParameters
from betop_planner.maps.map_model import RoadMap
from betop_planner.maps.route_path import RoutePath, build_route_path
from betop_planner.planners.baselines import (
    PlannerConfigError,
    StepTimer,
    braking_speeds,
    straight_line_trajectory,
)
from betop_planner.planners.fallback import FallbackGuard, GuardedPlanner
from betop_planner.planners.interface import PlannerInitialization
from betop_planner.scene import Scene
from betop_planner.trajectory import Trajectory

LEAD_NONE, LEAD_AGENT, LEAD_RED_LIGHT, LEAD_ROUTE_END = "none", "agent", "red_light", "route_end"
_PATH_BEHIND_S = 10.0  # [m] path kept behind ego for agent projection (agents alongside / just behind)


def _is_number(value: object) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


@dataclass(frozen=True)
class IDMPlannerConfig:
    """Configuration of :class:`IDMPlanner`; the first eight fields are nuPlan's ``idm_planner.yaml``.

    :param target_velocity: [m/s] desired speed where the lane has no speed limit (or always, without ``use_speed_limit``).
    :param min_gap_to_lead_agent: [m] minimum gap to the leader.
    :param headway_time: [s] desired time headway.
    :param accel_max: [m/s^2] maximum acceleration.
    :param decel_max: [m/s^2] maximum deceleration (positive); also the fallback braking.
    :param planned_trajectory_samples: nuPlan's sample count; horizon = samples x interval.
    :param planned_trajectory_sample_interval: [s] nuPlan's sample interval.
    :param occupancy_map_radius: [m] agents farther than this from ego's box centre are ignored.
    :param use_speed_limit: follow the lane speed limit instead of ``target_velocity``.
    :param lateral_margin: [m] extra half-width of the corridor beyond ego's half width.
    :param reanchor_distance: [m] recompute the path when ego is farther than this from it.
    :param reanchor_heading: [rad] recompute the path when ego's heading differs more than this from it.
    :param max_route_distance: [m] a route lane farther than this from ego does not count as "near".
    :param lateral_convergence_distance: [m] path length over which a lateral offset of ego decays to 0.
    :param idm_update_interval: [s] the IDM acceleration is re-evaluated at this interval and held in
        between (nuPlan evaluates it once per 0.5 s sample); rounded to a multiple of ``dt``.
    :param dt: [s] integration and output step.
    :param strict: re-raise step failures instead of falling back to braking (for debugging / tests).
    """

    target_velocity: float = 10.0
    min_gap_to_lead_agent: float = 1.0
    headway_time: float = 1.5
    accel_max: float = 1.0
    decel_max: float = 3.0
    planned_trajectory_samples: int = 16
    planned_trajectory_sample_interval: float = 0.5
    occupancy_map_radius: float = 40.0
    use_speed_limit: bool = True
    lateral_margin: float = 0.0
    reanchor_distance: float = 3.0
    reanchor_heading: float = math.pi / 3.0
    max_route_distance: float = 10.0
    lateral_convergence_distance: float = 10.0
    idm_update_interval: float = 0.5
    dt: float = DT
    strict: bool = False

    def __post_init__(self) -> None:
        positive = (
            "target_velocity",
            "headway_time",
            "accel_max",
            "decel_max",
            "planned_trajectory_sample_interval",
            "occupancy_map_radius",
            "reanchor_distance",
            "reanchor_heading",
            "max_route_distance",
            "lateral_convergence_distance",
            "idm_update_interval",
            "dt",
        )
        for name in positive:
            value = getattr(self, name)
            if not (_is_number(value) and np.isfinite(value) and value > 0):
                raise PlannerConfigError(f"IDM planner config '{name}' must be a positive number, got {value!r}")
        for name in ("min_gap_to_lead_agent", "lateral_margin"):
            value = getattr(self, name)
            if not (_is_number(value) and np.isfinite(value) and value >= 0):
                raise PlannerConfigError(f"IDM planner config '{name}' must be a non-negative number, got {value!r}")
        if int(self.planned_trajectory_samples) != self.planned_trajectory_samples or self.planned_trajectory_samples < 1:
            raise PlannerConfigError(
                f"IDM planner config 'planned_trajectory_samples' must be a positive integer, got {self.planned_trajectory_samples!r}"
            )
        if self.horizon_s < self.dt:
            raise PlannerConfigError(f"IDM planner horizon {self.horizon_s} s is shorter than its step {self.dt} s")

    @property
    def horizon_s(self) -> float:
        """:return: [s] planned horizon."""
        return self.planned_trajectory_samples * self.planned_trajectory_sample_interval

    @property
    def num_steps(self) -> int:
        """:return: rollout steps after the present."""
        return int(round(self.horizon_s / self.dt))

    @property
    def idm_update_steps(self) -> int:
        """:return: output steps between two IDM evaluations (>= 1)."""
        return max(int(round(self.idm_update_interval / self.dt)), 1)


@dataclass(frozen=True)
class Leads:
    """Everything the rollout may stop behind, as stations along the path.

    :param rear_station: [L] station of each leader's rear (or stop point).
    :param velocity: [L] speed along the path [m/s] (0 for stop points).
    :param kind: [L] LEAD_* name of each leader.
    """

    rear_station: np.ndarray
    velocity: np.ndarray
    kind: Tuple[str, ...]


class IDMPlanner(GuardedPlanner):
    """Route-following IDM planner (see the module docstring for behaviour and deviations from nuPlan).

    :param config: IDM and path parameters.
    :param vehicle: ego geometry.
    """

    def __init__(self, config: Optional[IDMPlannerConfig] = None, vehicle: VehicleParameters = PACIFICA) -> None:
        self._config = config or IDMPlannerConfig()
        self._vehicle = vehicle
        self._timer = StepTimer()
        self._map: Optional[RoadMap] = None
        self._route: Tuple[str, ...] = ()
        self._path: Optional[RoutePath] = None
        self._num_path_builds = 0
        self._guard = FallbackGuard(self._config.strict)
        self._lead_counts: Dict[str, int] = {}

    @property
    def config(self) -> IDMPlannerConfig:
        """:return: the configuration."""
        return self._config

    @property
    def path(self) -> Optional[RoutePath]:
        """:return: the path currently followed (None before the first step)."""
        return self._path

    def name(self) -> str:
        """:return: planner name."""
        return "idm"

    def initialize(self, initialization: PlannerInitialization) -> None:
        """Reset state and validate the route against the map (a bad route: every step brakes, see
        the module docstring).

        :param initialization: map, route, goal.
        """
        # statistics first: a route that fails validation must not leave the last scenario's behind
        self._timer.reset()
        self._num_path_builds = 0
        self._guard.reset()
        self._lead_counts = {k: 0 for k in (LEAD_NONE, LEAD_AGENT, LEAD_RED_LIGHT, LEAD_ROUTE_END)}
        self._path = None
        road_map = initialization.map
        route = road_map.validate_route(initialization.route_roadblock_ids, f"IDM planner, scenario '{initialization.scenario_id}'")
        self._map, self._route = road_map, route

    def generate_planner_report(self) -> Dict[str, object]:
        """:return: step count, compute time statistics, path builds, fallbacks and first-step leader kinds."""
        report = self._timer.report()
        report.update(
            {
                "num_path_builds": self._num_path_builds,
                **self._guard.report(),
                "lead_counts": dict(self._lead_counts),
            }
        )
        return report

    # ------------------------------------------------------------------ one step
    def _plan(self, scene: Scene) -> Trajectory:
        cfg = self._config
        ego = scene.ego_state
        pose = ego[: EgoIndex.HEADING + 1]
        station, lateral, heading = self._anchor(pose)
        leads = self._find_leads(scene, station)
        stations, _ = self._rollout(float(station), max(float(ego[EgoIndex.VX]), 0.0), leads)
        poses = self._poses_along_path(stations, float(station), float(lateral))
        states = ego_states_from_poses(poses, cfg.dt, self._vehicle)
        states[0] = ego
        return Trajectory(states, scene.time_s, cfg.dt)

    def _anchor(self, pose: np.ndarray) -> Tuple[float, float, float]:
        """Project ego onto the path, (re)building it when ego has left it. :return: station, lateral, heading."""
        cfg = self._config
        if self._path is not None:
            s, d, h = project_points(self._path.polyline, pose[:2])
            off_path = abs(float(d)) > cfg.reanchor_distance or abs(float(wrap_angle(pose[2] - h))) > cfg.reanchor_heading
            if not off_path:
                return float(s), float(d), float(h)
        assert self._map is not None  # set by initialize: compute_planner_trajectory plans only after it succeeded
        self._path = build_route_path(self._map, self._route, pose, cfg)
        self._num_path_builds += 1
        s, d, h = project_points(self._path.polyline, pose[:2])
        return float(s), float(d), float(h)

    def _find_leads(self, scene: Scene, ego_station: float) -> Leads:
        """Agents occupying the corridor ahead, red-light stop points and the route end."""
        assert self._path is not None  # _anchor set it this step
        cfg, path, veh = self._config, self._path, self._vehicle
        max_speed = max(float(path.lane_target_speed.max()), float(scene.ego_state[EgoIndex.VX]))
        lookahead_end = ego_station + veh.front_length + max_speed * cfg.horizon_s
        rear, vel, kind = [], [], []

        agents = scene.agents
        if agents.num_agents:
            present = agents.states[:, -1]  # [N, 5]
            ego_center = scene.ego_state[:2] + veh.rear_axle_to_center * np.array(
                [math.cos(scene.ego_state[EgoIndex.HEADING]), math.sin(scene.ego_state[EgoIndex.HEADING])]
            )
            near = agents.valid[:, -1] & (np.linalg.norm(present[:, :2] - ego_center, axis=-1) < cfg.occupancy_map_radius)
            if near.any():
                idx = np.nonzero(near)[0]
                poses = present[idx, : AgentIndex.HEADING + 1]  # [A, 3]
                corners = box_corners(poses, agents.sizes[idx, 0], agents.sizes[idx, 1])  # [A, 4, 2]
                pts = np.concatenate([corners, poses[:, None, :2]], axis=1)  # [A, 5, 2], centre last
                local = self._path.window(ego_station - _PATH_BEHIND_S, lookahead_end)
                s, d, h = project_points(local[0], pts)  # [A, 5] each
                s = s + local[1]
                half = veh.half_width + cfg.lateral_margin
                # a convex box meets the strip |d| <= half iff its lateral extent overlaps it
                overlaps = (d[:, :4].min(-1) <= half) & (d[:, :4].max(-1) >= -half)
                ahead = (s[:, 4] > ego_station) & (s[:, :4].min(-1) < lookahead_end)
                hit = overlaps & ahead
                if hit.any():
                    vxy = present[idx[hit], AgentIndex.VX : AgentIndex.VY + 1]  # [H, 2]
                    hc = h[hit, 4]
                    with np.errstate(invalid="ignore"):
                        along = vxy[:, 0] * np.cos(hc) + vxy[:, 1] * np.sin(hc)
                    # an agent whose velocity is not finite is where it is but its speed is unknown:
                    # treat it as standing (the cautious reading) instead of poisoning the rollout
                    along = np.where(np.isfinite(along), along, 0.0)
                    rear.extend(s[hit, :4].min(-1).tolist())
                    vel.extend(along.tolist())
                    kind.extend([LEAD_AGENT] * int(hit.sum()))

        ego_front = ego_station + veh.front_length
        for lane_id, stop in path.stop_stations.items():
            if scene.traffic_lights.get(lane_id) == TrafficLightStatus.RED and stop > ego_front:
                rear.append(stop)
                vel.append(0.0)
                kind.append(LEAD_RED_LIGHT)
        rear.append(path.length)
        vel.append(0.0)
        kind.append(LEAD_ROUTE_END)
        return Leads(np.asarray(rear), np.asarray(vel), tuple(kind))

    def _rollout(self, station: float, speed: float, leads: Leads) -> Tuple[np.ndarray, np.ndarray]:
        """IDM rollout behind the nearest leader, never passing the leader's rear.

        Leaders are frozen at their present stations (nuPlan), so the nearest one at the first step
        stays the nearest over the whole rollout.

        :return: ([T+1] stations of the rear axle, [T+1] speeds).
        """
        cfg, front = self._config, self._vehicle.front_length
        n, dt = cfg.num_steps, cfg.dt
        j = int(np.argmin(leads.rear_station))
        lead_rear, lead_speed = float(leads.rear_station[j]), float(leads.velocity[j])
        kind = leads.kind[j] if lead_rear - (station + front) < _influence_gap(speed, cfg) else LEAD_NONE
        self._lead_counts[kind] = self._lead_counts.get(kind, 0) + 1
        assert self._path is not None  # _anchor set it this step
        lane_start = self._path.lane_start.tolist()
        lane_speed = self._path.lane_target_speed.tolist()
        stations, speeds = np.empty(n + 1), np.empty(n + 1)
        stations[0], speeds[0] = station, speed
        hold = cfg.idm_update_steps
        acc = 0.0
        for t in range(n):
            if t % hold == 0:
                target = lane_speed[max(bisect.bisect_right(lane_start, station) - 1, 0)]
                acc = float(
                    idm_acceleration(
                        speed,
                        max(lead_rear - (station + front), 0.0),
                        lead_speed,
                        target,
                        cfg.min_gap_to_lead_agent,
                        cfg.headway_time,
                        cfg.accel_max,
                        cfg.decel_max,
                    )
                )
            new_speed = max(speed + dt * acc, 0.0)
            # trapezoid positions (nuPlan: forward Euler, which moves the first step at the present
            # speed): the speeds the controller reads off the poses then equal the IDM speeds
            new_station = station + 0.5 * dt * (speed + new_speed)
            limit = max(lead_rear - front, station)
            if new_station > limit:
                new_speed = min(new_speed, (limit - station) / dt)
                new_station = limit
            station, speed = new_station, new_speed
            stations[t + 1], speeds[t + 1] = station, speed
        return stations, speeds

    def _poses_along_path(self, stations: np.ndarray, station0: float, lateral0: float) -> np.ndarray:
        """Rear-axle poses at the stations, with ego's present lateral offset decaying smoothly.

        :return: [T, 3] poses.
        """
        assert self._path is not None  # _anchor set it this step
        base = interpolate_polyline(self._path.polyline, stations)  # [T, 3]
        length = self._config.lateral_convergence_distance
        u = np.clip((stations - station0) / length, 0.0, 1.0)
        offset = lateral0 * (1.0 - u * u * (3.0 - 2.0 * u))  # smoothstep from lateral0 to 0
        slope = -lateral0 * 6.0 * u * (1.0 - u) / length  # d offset / d station
        normal = np.stack([-np.sin(base[:, 2]), np.cos(base[:, 2])], -1)
        poses = base.copy()
        poses[:, :2] += offset[:, None] * normal
        poses[:, 2] = wrap_angle(base[:, 2] + np.arctan(slope))
        return poses

    def _braking(self, scene: Scene) -> Trajectory:
        ego = scene.ego_state
        speeds = braking_speeds(float(ego[EgoIndex.VX]), self._config.decel_max, self._config.num_steps, self._config.dt)
        return straight_line_trajectory(ego, speeds, scene.time_s, self._config.dt)


def _influence_gap(speed: float, config: IDMPlannerConfig) -> float:
    """Gap below which a leader counts as influencing ego in the report's lead statistics.

    :param speed: [m/s] ego speed.
    :param config: planner config.
    :return: [m] the distance covered at the larger of ego speed and target speed over the horizon.
    """
    return max(speed, config.target_velocity) * config.horizon_s
