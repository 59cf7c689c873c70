"""PDM-Closed (tuplan_garage's ``PDMClosedPlanner``) over the core's scene, with a pluggable motion model.

Each step:

1. forecast the other agents with the motion model (default: PDM's constant velocity, agents
   within 50 m of ego's box centre) over the trajectory horizon (8 s) and turn it into occupancy
   (:class:`PDMObservation`); red route connectors are obstacles of the leader search only;
2. (re)build the centreline when ego has left it (the route cut before a connector overlapping an
   earlier one, searched at most ``ROUTE_SEARCH_DEPTH`` roadblocks ahead, as tuplan_garage's route
   correction and centreline search do), and unroll the 15 IDM proposals
   (:mod:`~betop_planner.planners.pdm.proposals`) over the full 8 s at once;
3. simulate the first 4 s (40 steps) of every proposal with the batched LQR tracker + kinematic
   bicycle (:func:`~betop_planner.control.controller.rollout_lqr_bicycle`; by default with
   tuplan_garage's velocity fit, ``tracker_velocity_fit``);
4. score them (:class:`~betop_planner.metrics.pdm_scorer.PDMScorer` with ``TUPLAN_SCORER``: the
   lanes as drivable area and tuplan_garage's comfort windows) against the occupancy held every
   ``observation_sample_steps`` steps (tuplan_garage's forecast resolution);
5. emergency brake (tuplan_garage's ``PDMEmergencyBrake``, mode "collision"): when the best
   proposal has an at-fault collision within 2 s and ego is at most 5 m/s, brake; otherwise
   output the best proposal's 8 s unroll (tuplan_garage extends the winner with the same IDM
   policy; unrolling all proposals to 8 s up front gives the same states).

``benchmarks/tuplan_pdm_crosscheck.py`` compares it with tuplan_garage's planner step by step
(docs/crosscheck.md). Where it differs, and why: the centreline is rebuilt when ego is more than
``reanchor_distance`` from it (tuplan_garage builds it once per scenario: ``reanchor_distance``
very large gives that); the emergency brake outputs a straight trajectory decelerating at
``emergency_decel`` (tuplan_garage outputs poses at a P-controlled crawl speed, which the tracker
turns into a hard brake); the collision and TTC checks use box arithmetic instead of shapely
queries (the same answers on boxes).

Failure handling: for an empty route, unknown roadblocks or a route without lanes (an empty map),
:meth:`PDMClosedPlanner.initialize` fails with a :class:`~betop_planner.maps.map_model.MapError`;
the guard (:class:`~betop_planner.planners.fallback.GuardedPlanner`) keeps it and every step of the
scenario brakes with the reason (``initialize_failed: ...``) unless ``strict``, which raises it. At
a step, any failure (ego off the map, no route lane near ego, a motion model error) returns a
straight braking trajectory and is recorded in the report's ``fallbacks`` unless ``strict``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import ClassVar, Dict, List, Optional, Sequence, Set, Tuple, Type

import numpy as np
import shapely

from betop_planner.common.checked_fields import CheckedConfig, choice, flag, integer, positive
from betop_planner.common.geometry import project_points, wrap_angle
from betop_planner.common.kinematics import ego_states_from_poses
from betop_planner.common.lqr import VELOCITY_FIT_TUPLAN, VELOCITY_FITS, LQRParameters
from betop_planner.common.state import DT, EgoIndex
from betop_planner.common.vehicle import PACIFICA, VehicleParameters
from betop_planner.control.controller import rollout_lqr_bicycle
from betop_planner.maps.map_model import RoadMap
from betop_planner.metrics.pdm_scorer import COMFORT_WINDOWS_TUPLAN, DRIVABLE_LANES, PDMScorer, PDMScorerConfig, PDMScores
from betop_planner.planners.baselines import PlannerConfigError, StepTimer, braking_speeds, straight_line_trajectory
from betop_planner.planners.fallback import FallbackGuard, GuardedPlanner
from betop_planner.planners.interface import PlannerInitialization
from betop_planner.planners.pdm.motion_models import ConstantVelocityMotionModel, MotionModel
from betop_planner.planners.pdm.observation import MODES_ALL, MODES_MOST_LIKELY, PDMObservation
from betop_planner.planners.pdm.proposals import (
    ProposalConfig,
    ProposalPaths,
    Proposals,
    RedLights,
    build_proposal_paths,
    generate_proposals,
)
from betop_planner.scene import Scene
from betop_planner.trajectory import Trajectory

STAGES = ("forecast", "proposals", "simulation", "scoring")
ROUTE_SEARCH_DEPTH = 30  # roadblocks: tuplan_garage's centreline search ends this far along the route
LOOP_OVERLAP_AREA = 1.0  # [m^2] route connectors overlapping more than this close a loop (tuplan_garage)
#: PDM-Closed's scorer: tuplan_garage's rules where they differ from nuPlan's metrics (the lanes as
#: the drivable area, found within its 50 m map radius; its comfort windows). The planner is the
#: baseline a swapped-in planner is compared against, so it keeps tuplan_garage's choices; our
#: PDMScore metric keeps nuPlan's.
TUPLAN_SCORER = PDMScorerConfig(drivable_area=DRIVABLE_LANES, comfort_windows=COMFORT_WINDOWS_TUPLAN, lane_search_radius=50.0)


@dataclass(frozen=True)
class PDMClosedConfig(CheckedConfig):
    """Configuration of :class:`PDMClosedPlanner` (defaults: tuplan_garage's ``pdm_closed_planner.yaml``).

    :param proposal: proposal set (paths x IDM policies).
    :param scorer: scorer weights and thresholds.
    :param proposal_steps: steps of the simulated and scored horizon (4 s).
    :param trajectory_steps: steps of the output trajectory (8 s).
    :param dt: [s] step of proposals, forecast and output.
    :param emergency_time_to_collision_s: [s] brake when the best proposal collides at fault this soon.
    :param emergency_max_speed: [m/s] ... and ego is not faster than this.
    :param emergency_decel: [m/s^2] deceleration of the brake trajectory.
    :param observation_modes: "most_likely" or "all" (how multi-modal forecasts become occupancy).
    :param reanchor_distance: [m] rebuild the centreline when ego is farther than this from it.
    :param reanchor_heading: [rad] ... or its heading differs more than this.
    :param observation_sample_steps: the scorer sees the forecast every this many steps, held in
        between (tuplan_garage's ``observation_sample_res``).
    :param tracker_velocity_fit: the proposal simulation's LQR velocity fit (``VELOCITY_FITS``:
        tuplan_garage's batched tracker by default; ``"nuplan"`` is nuPlan's LQRTracker).
    :param strict: re-raise step failures instead of braking (debugging / tests).
    """

    config_owner: ClassVar[str] = "PDM-Closed config"
    config_error: ClassVar[Type[Exception]] = PlannerConfigError
    proposal: ProposalConfig = field(default_factory=ProposalConfig)
    scorer: PDMScorerConfig = field(default_factory=lambda: TUPLAN_SCORER)
    proposal_steps: int = integer(40, minimum=2)
    trajectory_steps: int = integer(80, minimum=2)
    dt: float = positive(DT)
    emergency_time_to_collision_s: float = 2.0
    emergency_max_speed: float = 5.0
    emergency_decel: float = positive(4.05)
    observation_modes: str = choice(MODES_MOST_LIKELY, (MODES_MOST_LIKELY, MODES_ALL))
    reanchor_distance: float = positive(3.0)
    reanchor_heading: float = positive(math.pi / 3.0)
    observation_sample_steps: int = integer(2, minimum=1)
    tracker_velocity_fit: str = choice(VELOCITY_FIT_TUPLAN, VELOCITY_FITS)
    strict: bool = flag(False)

    def __post_init__(self) -> None:
        super().__post_init__()  # each field's rule
        if self.trajectory_steps < self.proposal_steps:  # the one rule across fields
            raise PlannerConfigError("PDM-Closed trajectory_steps must be >= proposal_steps")


def _roadblock_polygon(road_map: RoadMap, roadblock_id: str) -> object:
    """:return: a roadblock's outline (its lanes' union where the map gives none)."""
    block = road_map.roadblock(roadblock_id)
    if block.polygon is not None:
        return block.polygon
    return shapely.union_all([road_map.lane(lane_id).polygon for lane_id in block.lane_ids])


def cut_route_loops(road_map: RoadMap, route: Sequence[str]) -> tuple:
    """The route up to the first roadblock connector that overlaps an earlier one on it.

    tuplan_garage's route correction (``remove_route_loops``) takes such an overlap for a loop
    through an intersection and ends the route there; PDM-Closed's centreline, on-route lanes and
    red lights then come from what is left. Its other corrections (an ego starting off the route,
    consecutive roadblocks that are not linked) leave a route of linked roadblocks from ego's unchanged.

    :param road_map: the map. :param route: roadblock ids in driving order.
    :return: the route, repeated ids dropped, cut before the first overlapping connector.
    """
    blocks = tuple(dict.fromkeys(route))
    seen: List[object] = []
    for i, block_id in enumerate(blocks):
        if not road_map.roadblock(block_id).is_connector:
            continue
        polygon = _roadblock_polygon(road_map, block_id)
        if seen and i > 0 and any(shapely.area(shapely.intersection(polygon, other)) > LOOP_OVERLAP_AREA for other in seen):
            return blocks[:i]
        seen.append(polygon)
    return blocks


@dataclass(frozen=True)
class PDMStep:
    """What one planning step decided (for tests, visualisation and reports).

    :param proposals: the unrolled proposals.
    :param simulated: [B, proposal_steps + 1, EgoIndex.SIZE] LQR + bicycle forecast of each.
    :param scores: their scores.
    :param observation: the forecast occupancy.
    :param chosen: index of the output proposal (-1 when braking).
    :param emergency_brake: the emergency brake fired.
    """

    proposals: Proposals
    simulated: np.ndarray
    scores: PDMScores
    observation: PDMObservation
    chosen: int
    emergency_brake: bool


class PDMClosedPlanner(GuardedPlanner):
    """PDM-Closed with a pluggable motion model (see the module docstring).

    :param config: planner configuration.
    :param motion_model: forecasts the other agents; default PDM's constant velocity.
    :param vehicle: ego geometry.
    """

    def __init__(
        self,
        config: Optional[PDMClosedConfig] = None,
        motion_model: Optional[MotionModel] = None,
        vehicle: VehicleParameters = PACIFICA,
    ) -> None:
        self._config = config or PDMClosedConfig()
        self._motion_model: MotionModel = motion_model if motion_model is not None else ConstantVelocityMotionModel()
        self._vehicle = vehicle
        self._timer = StepTimer()
        self._map: Optional[RoadMap] = None
        self._route: tuple = ()
        self._route_lanes: Tuple[str, ...] = ()
        self._scorer: Optional[PDMScorer] = None
        self._paths: Optional[ProposalPaths] = None
        self._collided: Set[str] = set()
        self._stage_s: Dict[str, List[float]] = {k: [] for k in STAGES}
        self._guard = FallbackGuard(self._config.strict)
        self._num_brakes = 0
        self._num_path_builds = 0
        self.last_step: Optional[PDMStep] = None

    @property
    def config(self) -> PDMClosedConfig:
        """:return: the configuration."""
        return self._config

    @property
    def motion_model(self) -> MotionModel:
        """:return: the motion model."""
        return self._motion_model

    def name(self) -> str:
        """:return: planner name."""
        return "pdm_closed"

    def initialize(self, initialization: PlannerInitialization) -> None:
        """Reset per-scenario state and validate the route against the map (a bad route: every
        step brakes, see the module docstring).

        :param initialization: map, route, goal.
        """
        # statistics first: a route that fails validation must not leave the last scenario's behind
        self._paths, self._collided = None, set()
        self._timer.reset()
        self._stage_s = {k: [] for k in STAGES}
        self._num_brakes, self._num_path_builds = 0, 0
        self._guard.reset()
        self.last_step = None
        road_map = initialization.map
        route = road_map.validate_route(initialization.route_roadblock_ids, f"PDM-Closed, scenario '{initialization.scenario_id}'")
        route = cut_route_loops(road_map, route)
        self._map, self._route = road_map, route
        self._route_lanes = tuple(lid for rb in route for lid in road_map.roadblock(rb).lane_ids)
        self._scorer = PDMScorer(road_map, route, self._config.scorer, self._vehicle)

    def generate_planner_report(self) -> Dict[str, object]:
        """:return: step timings (total and per stage, ms), brakes, path builds and fallbacks."""
        report = self._timer.report()
        for stage, values in self._stage_s.items():
            report[f"{stage}_mean_ms"] = float(np.mean(values) * 1e3) if values else float("nan")
        report.update(
            {
                "num_emergency_brakes": self._num_brakes,
                "num_path_builds": self._num_path_builds,
                **self._guard.report(),
            }
        )
        return report

    # ------------------------------------------------------------------ one step
    def _plan(self, scene: Scene) -> Trajectory:
        cfg, veh = self._config, self._vehicle
        ego = scene.ego_state
        if not np.isfinite(ego).all():
            raise ValueError("ego state holds non-finite values")
        t0 = time.perf_counter()
        paths = self._anchor(ego[: EgoIndex.HEADING + 1])
        forecast = self._motion_model.predict(scene, cfg.trajectory_steps, cfg.dt)
        observation = PDMObservation.from_forecast(forecast, ego, tuple(self._collided), cfg.observation_modes, veh)
        self._collided.update(observation.collided_track_ids)
        t1 = time.perf_counter()
        s_ego, _, _ = project_points(paths.route.polyline, ego[:2])
        assert self._map is not None  # set by initialize(), as the scorer is
        red = RedLights.of_route(self._map, self._route_lanes, scene.traffic_lights, tuple(self._collided))
        # a red connector ego already stands in is passed (tuplan_garage counts it as collided)
        inside = red.containing(ego, veh)
        if inside:
            self._collided.update(inside)
            red = RedLights.of_route(self._map, self._route_lanes, scene.traffic_lights, tuple(self._collided))
        proposals = generate_proposals(paths, ego, observation, red, cfg.trajectory_steps, cfg.dt, cfg.proposal, veh, cfg.proposal_steps)
        t2 = time.perf_counter()
        b = proposals.poses.shape[0]
        simulated = rollout_lqr_bicycle(
            np.repeat(ego[None], b, axis=0),
            proposals.poses[:, : cfg.proposal_steps + 1],
            cfg.dt,
            cfg.proposal_steps,
            cfg.dt,
            veh,
            LQRParameters(velocity_fit=cfg.tracker_velocity_fit),
        )
        t3 = time.perf_counter()
        # progress differences only need the stretch ego can reach; a short polyline projects faster
        reach = float(s_ego) + float(np.abs(proposals.stations[:, cfg.proposal_steps] - proposals.stations[:, 0]).max())
        centreline, _ = paths.route.window(float(s_ego) - 10.0, reach + 10.0)
        assert self._scorer is not None  # initialize() built it (a failed one brakes every step, so _plan never runs)
        scores = self._scorer.score(simulated, observation.held(cfg.observation_sample_steps), centreline, cfg.dt)
        t4 = time.perf_counter()
        for stage, dur in zip(STAGES, (t1 - t0, t2 - t1, t3 - t2, t4 - t3)):
            self._stage_s[stage].append(dur)

        best = scores.best
        speed = float(np.hypot(ego[EgoIndex.VX], ego[EgoIndex.VY]))
        brake = scores.collision_time_s[best] <= cfg.emergency_time_to_collision_s and speed <= cfg.emergency_max_speed
        self.last_step = PDMStep(proposals, simulated, scores, observation, -1 if brake else best, bool(brake))
        if brake:
            self._num_brakes += 1
            return self._braking(scene)
        states = ego_states_from_poses(proposals.poses[best], cfg.dt, veh)
        return Trajectory(states, scene.time_s, cfg.dt)

    def _anchor(self, pose: np.ndarray) -> ProposalPaths:
        """The proposal paths, rebuilt when ego has left the centreline."""
        cfg = self._config
        if self._paths is not None:
            _, d, h = project_points(self._paths.route.polyline, pose[:2])
            if abs(float(d)) <= cfg.reanchor_distance and abs(float(wrap_angle(pose[2] - h))) <= cfg.reanchor_heading:
                return self._paths
        assert self._map is not None  # set by initialize(), as the scorer is
        paths = build_proposal_paths(self._map, self._route, pose, cfg.proposal)
        # tuplan_garage searches the centreline only as far as ROUTE_SEARCH_DEPTH roadblocks from ego's
        route = tuple(dict.fromkeys(self._route))
        start = route.index(self._map.lane(paths.route.lane_ids[0]).roadblock_id)
        if len(route) - start > ROUTE_SEARCH_DEPTH:
            paths = build_proposal_paths(self._map, route[start : start + ROUTE_SEARCH_DEPTH], pose, cfg.proposal)
        self._paths = paths
        self._num_path_builds += 1
        return self._paths

    def _braking(self, scene: Scene) -> Trajectory:
        ego = scene.ego_state
        cfg = self._config
        speed = float(ego[EgoIndex.VX]) if np.isfinite(ego[EgoIndex.VX]) else 0.0
        return straight_line_trajectory(ego, braking_speeds(speed, cfg.emergency_decel, cfg.trajectory_steps, cfg.dt), scene.time_s, cfg.dt)
