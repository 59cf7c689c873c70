"""The BeTop planner: BeTopNet's branched ego plans ranked by the contingency-branch scorer.

Each step: scene -> features (``features/builder.py``) -> batch of one (``features/collate.py``)
-> BeTopNet forward -> M x M_J full 8 s ego plans, agent predictions and topology -> scoring ->
the chosen plan in the world frame as rear-axle states at 0.1 s (states[0] = the present ego
state, then the model's 80 future steps; velocities and accelerations from the path,
``common/kinematics.ego_states_from_poses``).

Scoring modes (``BeTopPlannerConfig.scoring``):

- ``"contingency"`` (the paper's inference): score_k = confidence_k - lambda_m x C_k, see
  :mod:`~betop_planner.planners.betop_scoring`. C_k is the repulsive potential of the plan's
  trunk against the predicted agents (the training loss's C_M), plus two terms on how the
  controller would drive the plan's first ``drivable_steps`` (the LQR tracker + kinematic bicycle
  rollout): ``drivable_weight`` x the share of it that ego's footprint spends off the drivable
  area, and ``pdm_cost_weight`` x (1 - its PDM score) against BeTopNet's own agent forecast
  (at-fault collisions, drivable area, driving direction, TTC, comfort, progress over 4 s). The
  paper's C_M cites PDM's short-term score for inference; the trunk's potential alone sees
  neither the kerb nor what the plan meets after the 3 s trunk (measured: ``docs/results.md``,
  0.7.0 and 0.8.0). With ``brake_candidates`` E > 0 the paths of the E most confident plans
  are also scored driven at ``brake_decel`` to a stop (each with its source plan's confidence
  and its own trunk cost, and only where its source collides in the PDM term's rollout): where
  the network's speed profiles meet an agent, the same path braked is the option PDM-Closed's
  proposal set always holds (``docs/results.md``, 0.9.0). With ``centreline_candidates`` E > 0
  the speed profiles of the E most confident plans are also scored driven along the route's
  centreline (the PDM term's progress reference), each wherever that path holds its whole 8 s
  travel (not where ego's lane ends and the route goes on in the next): where the network's path
  is what fails (a turn cut across the kerb, a drift over the centre line beside a cyclist, a
  merge that overshoots the target lane) its timing is kept on the path PDM-Closed's proposals
  follow (``docs/results.md``, 0.9.4).
- ``"pdm"`` (what the authors' released planner does): the ``pdm_top_k`` most confident plans
  are simulated for ``pdm_steps`` with the LQR tracker + kinematic bicycle and scored by
  :class:`~betop_planner.metrics.pdm_scorer.PDMScorer` against BeTopNet's own agent predictions
  (:class:`~betop_planner.planners.pdm.betop_motion_model.BeTopMotionModel`); the rank is
  PDM score + ``pdm_confidence_weight`` x softmax(confidence).

Safety net: a non-finite network output, or every trunk passing within ``imminent_distance`` of
a predicted agent within ``imminent_steps`` (all plans collide at once; 0.2 m since 0.7.0, 0.5 m
before), outputs a straight brake and is recorded with its reason; any exception in a step is caught by
:class:`~betop_planner.planners.fallback.FallbackGuard` (unless ``strict``).

The model is loaded once per planner (constructor), on CPU unless ``device`` says otherwise, in
eval mode, and run under ``torch.inference_mode()``.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from typing import Any, Dict, List, Optional, Tuple

import numpy as np
import torch
from torch import Tensor, nn

from betop_planner.common.geometry import project_points, to_global_poses, to_local_poses
from betop_planner.common.kinematics import ego_states_from_poses
from betop_planner.common.state import DT, NUM_FUTURE_STEPS, EgoIndex
from betop_planner.common.vehicle import PACIFICA, VehicleParameters
from betop_planner.control.controller import rollout_lqr_bicycle
from betop_planner.features.spec import FeatureSpec
from betop_planner.maps.map_model import MapError, RoadMap
from betop_planner.metrics.pdm_scorer import PDMScorer, PDMScorerConfig, PDMScores
from betop_planner.model.build import betop_model_factory
from betop_planner.model.costs import clearance_cost, trunk_marginal_clearance
from betop_planner.planners.baselines import PlannerConfigError, StepTimer, braking_speeds, straight_line_trajectory
from betop_planner.planners.betop_inference import (
    CAP_NONE,
    MOTION_MODES,
    BeTopInference,
    BeTopOutputs,
    BeTopPlannerError,
    ModelFactory,
    _stage_report,
    check_model_compatible,
    check_num_decoded_agents,
    complete_undecoded_agents,
    forecast_from_outputs,
)
from betop_planner.planners.betop_scoring import (
    along_centreline,
    braked_along_path,
    contingency_scores,
    imminent_collision,
    offroad_fraction,
    pdm_combined_scores,
    plan_confidence,
    plan_costs,
)
from betop_planner.planners.fallback import FallbackGuard, GuardedPlanner
from betop_planner.planners.interface import PlannerInitialization, PlannerInput
from betop_planner.planners.pdm.observation import MODES_ALL, MODES_MOST_LIKELY, PDMObservation
from betop_planner.planners.pdm.proposals import ProposalConfig, build_proposal_paths
from betop_planner.planners.plan_sources import (
    NETWORK_SOURCES,
    PLAN_SOURCES,
    SOURCE_BRAKED,
    SOURCE_CENTRELINE,
    SOURCE_FALLBACK,
    SOURCE_NETWORK_OTHER,
    SOURCE_NETWORK_TOP1,
    SOURCE_SAFETY_BRAKE,
    source_counts,
    step_count_key,
)
from betop_planner.planners.shipped import SHIPPED
from betop_planner.scene import Scene
from betop_planner.trajectory import Trajectory

SCORING_CONTINGENCY = "contingency"
SCORING_PDM = "pdm"
SCORING_MODES = (SCORING_CONTINGENCY, SCORING_PDM)
STAGES = ("features", "inference", "scoring")
REASON_NON_FINITE = "non_finite_output"
REASON_IMMINENT = "imminent_collision"
REASON_EXCEPTION = "exception"
MAX_RECORDED_FALLBACKS = 20
#: named presets of the BeTop planner: config fields that differ from :class:`BeTopPlannerConfig`'s
#: defaults. ``betop_network`` is the paper's inference over the network's own plans: the 36
#: plans only (no braked paths, no centreline candidates), ranked by confidence - lambda_m x C_k with
#: C_k = the trunk's repulsive cost C_M + (1 - PDM's short-term score of the plan's tracked rollout),
#: the short-term evaluation the paper cites; no separate drivable-area term (PDM's score holds
#: drivable-area compliance as a multiplier already)
PRESETS: Dict[str, Dict[str, object]] = {
    "betop": {},
    "betop_network": {"brake_candidates": 0, "centreline_candidates": 0, "drivable_weight": 0.0},
}
REANCHOR_DISTANCE = 3.0  # [m] rebuild the scorer's centreline when ego is farther from it (PDM-Closed's value)


# ------------------------------------------------------------------------------------------ planner
@dataclass(frozen=True)
class BeTopPlannerConfig:
    """Configuration of :class:`BeTopPlanner` (defaults: the paper's inference).

    :param checkpoint: BeTopNet checkpoint file; ``"shipped"`` (default) is the model shipped in the
        package (``betop_planner/checkpoints/``, see its model card). Unused when a model is passed in code.
    :param device: torch device ("cpu" or "cuda").
    :param num_threads: torch CPU threads (None: leave torch's setting).
    :param scoring: "contingency" (paper) or "pdm" (authors' released planner).
    :param lambda_m: weight of the short-term cost (paper: 0.5).
    :param drivable_weight: weight of the off-road share (footprint off the drivable area) of each
        plan's first ``drivable_steps`` steps inside C_k (0 disables it).
    :param drivable_steps: steps of each plan's tracked rollout (its first ``drivable_steps`` as the
        reference) that the drivable and PDM terms check.
    :param pdm_cost_weight: weight of (1 - PDM score) of each plan's tracked rollout against the
        model's forecast (``pdm_motion_mode``, ``pdm_observation_modes``) inside C_k (0 disables it;
        it is also off in a scenario without a route).
    :param brake_candidates: the paths of this many most confident plans are also scored at a
        constant deceleration to a stop (``brake_decel``), beside the 36 plans, each only where its
        source plan collides in the PDM term's rollout (0: the model's plans only, the paper's set).
    :param brake_decel: [m/s^2] deceleration of those candidates.
    :param centreline_candidates: the speed profiles of this many most confident plans are also
        scored driven along the route's centreline (``betop_scoring.along_centreline``), beside the
        plans and the braked paths (0: none, 0.9.3's planner), each only where the route's path
        holds the candidate's whole 8 s travel (not where ego's lane ends and the route goes on in
        the next one, where a candidate would stop at the lane's end; ``docs/results.md``, 0.9.4).
    :param repulsive_radius: [m] cut-off of phi = 1 / (1 + d), the training loss's (the authors' 3 m;
        None: phi everywhere). The costs and the safety net are on the footprint clearance between
        the ego's box and each predicted agent's box.
    :param num_interactive: K_M, interactive agents of the "joint" forecast (chosen among the
        decoded agents).
    :param pdm_top_k: plans (most confident first) simulated and scored in "pdm" mode.
    :param pdm_confidence_weight: weight of softmax(confidence) added to the PDM score.
    :param pdm_steps: simulated / scored steps in "pdm" mode (4 s).
    :param pdm_motion_mode: forecast used by the PDM scorer (both modes): "top1" or "joint", the
        network's own (BeTop-PDM's reversal hold, off-route mean and speed cap each lost here:
        ``docs/results.md``, "Retired in 0.10.0").
    :param pdm_observation_modes: "most_likely" or "all" (how multi-modal forecasts become occupancy).
    :param imminent_steps: steps of the imminent-collision check (1 s).
    :param imminent_distance: [m] a trunk closer than this to a predicted agent counts as colliding
        (the footprint clearance, the gap between the two bodies; 0 disables the check). At 0.5 m
        it braked beside cyclists and pedestrians 10-25 times a scenario; at 0.2 m the shipped model
        drives val as without it, and a less trained checkpoint keeps its saves (``docs/results.md``).
    :param emergency_decel: [m/s^2] deceleration of the fallback brake.
    :param strict: re-raise step failures instead of braking (debugging / tests).
    :param num_decoded_agents: agents the network decodes, ego and the nearest ones (inference
        speed; the others get a constant-velocity forecast); None decodes every feature slot.
    """

    checkpoint: Optional[str] = SHIPPED
    device: str = "cpu"
    num_threads: Optional[int] = None
    scoring: str = SCORING_CONTINGENCY
    lambda_m: float = 0.5
    drivable_weight: float = 2.0
    drivable_steps: int = 40
    pdm_cost_weight: float = 1.0
    brake_candidates: int = 6
    brake_decel: float = 1.5
    centreline_candidates: int = 6
    repulsive_radius: Optional[float] = 3.0
    num_interactive: int = 4
    pdm_top_k: int = 10
    pdm_confidence_weight: float = 0.3
    pdm_steps: int = 40
    pdm_motion_mode: str = "top1"
    pdm_observation_modes: str = MODES_MOST_LIKELY
    imminent_steps: int = 10
    imminent_distance: float = 0.2
    emergency_decel: float = 4.05
    strict: bool = False
    num_decoded_agents: Optional[int] = None

    def __post_init__(self) -> None:
        choices = {
            "scoring": SCORING_MODES,
            "pdm_motion_mode": MOTION_MODES,
            "pdm_observation_modes": (MODES_MOST_LIKELY, MODES_ALL),
        }
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise PlannerConfigError(f"BeTop planner '{name}' must be one of {allowed}, got {getattr(self, name)!r}")
        for name in ("num_interactive", "pdm_top_k", "pdm_steps", "imminent_steps", "drivable_steps"):
            value = getattr(self, name)
            if int(value) != value or value < 1:
                raise PlannerConfigError(f"BeTop planner '{name}' must be a positive integer, got {value!r}")
        for name in ("lambda_m", "pdm_confidence_weight", "imminent_distance", "drivable_weight", "pdm_cost_weight"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise PlannerConfigError(f"BeTop planner '{name}' must be a non-negative number, got {value!r}")
        if int(self.brake_candidates) != self.brake_candidates or self.brake_candidates < 0:
            raise PlannerConfigError(f"BeTop planner 'brake_candidates' must be a non-negative integer, got {self.brake_candidates!r}")
        if int(self.centreline_candidates) != self.centreline_candidates or self.centreline_candidates < 0:
            raise PlannerConfigError(f"BeTop planner 'centreline_candidates' must be a non-negative integer, got {self.centreline_candidates!r}")
        if not (np.isfinite(self.brake_decel) and self.brake_decel > 0):
            raise PlannerConfigError(f"BeTop planner 'brake_decel' must be positive, got {self.brake_decel!r}")
        if not (np.isfinite(self.emergency_decel) and self.emergency_decel > 0):
            raise PlannerConfigError(f"BeTop planner 'emergency_decel' must be positive, got {self.emergency_decel!r}")
        check_num_decoded_agents(self.num_decoded_agents, "BeTop planner")


@dataclass(frozen=True)
class BeTopStep:
    """What one step saw and decided (for renders, tests and reports); world frame.

    :param plans_xy: [K, T, 2] rear-axle positions of every full plan (contingency mode: K = 36
        + ``brake_candidates`` + ``centreline_candidates``, the 36 model plans first, then the
        braked paths, then the centreline candidates).
    :param confidence: [K] confidence term of each plan.
    :param cost: [K] short-term cost C_k (contingency mode; NaN in "pdm" mode).
    :param scores: [K] final ranking score (-inf for plans not considered in "pdm" mode).
    :param chosen: index of the output plan (-1 when braking).
    :param predictions: [N, M, T, 2] agents' predicted box centres (feature slots 1..N).
    :param prediction_probs: [N, M] their mode probabilities.
    :param prediction_agent_index: [N] indices into ``scene.agents``.
    :param topology_scores: [N] ego -> agent topology probability (max over ego's modes).
    :param fallback: why the step braked ("" when it did not).
    :param source: where the output plan came from (one of :data:`PLAN_SOURCES`).
    """

    plans_xy: np.ndarray
    confidence: np.ndarray
    cost: np.ndarray
    scores: np.ndarray
    chosen: int
    predictions: np.ndarray
    prediction_probs: np.ndarray
    prediction_agent_index: np.ndarray
    topology_scores: np.ndarray
    fallback: str = ""
    source: str = ""


class BeTopPlanner(GuardedPlanner):
    """BeTopNet planner with the contingency-branch scorer (see the module docstring).

    :param config: planner configuration.
    :param model: a BeTopNet to use instead of loading ``config.checkpoint`` (tests, notebooks).
    :param inference: a shared model runner (wins over ``model`` and ``checkpoint``).
    :param spec: feature sizes.
    :param model_factory: config dict -> fresh model, used to load the checkpoint.
    :param vehicle: ego geometry.
    :param name: the planner's name in results (a key of :data:`PRESETS`).
    """

    def __init__(
        self,
        config: Optional[BeTopPlannerConfig] = None,
        model: Optional[nn.Module] = None,
        inference: Optional[BeTopInference] = None,
        spec: FeatureSpec = FeatureSpec(),
        model_factory: ModelFactory = betop_model_factory,
        vehicle: VehicleParameters = PACIFICA,
        name: str = "betop",
    ) -> None:
        if name not in PRESETS:
            raise PlannerConfigError(f"BeTop planner name must be one of {sorted(PRESETS)}, got {name!r}")
        self._name = name
        self._config = config or BeTopPlannerConfig()
        cfg = self._config
        if inference is None:
            if model is not None:
                inference = BeTopInference(model, spec, cfg.device, cfg.num_threads, vehicle, cfg.num_decoded_agents)
            else:
                inference = BeTopInference.from_checkpoint(
                    cfg.checkpoint, spec, cfg.device, cfg.num_threads, model_factory, vehicle, cfg.num_decoded_agents
                )
        self.inference = inference
        self._vehicle = vehicle
        self._timer = StepTimer()
        self._guard = FallbackGuard(cfg.strict, blind_check=True)  # planners/blind.py: no map -> brake, recorded
        self._scoring_s: List[float] = []
        self._records: List[Dict[str, object]] = []
        self._reasons: Dict[str, int] = {REASON_NON_FINITE: 0, REASON_IMMINENT: 0}
        self._map: Optional[RoadMap] = None
        self._route: tuple = ()
        self._scorer: Optional[PDMScorer] = None
        self._paths = None
        self._station_memo: Optional[tuple] = None
        self._collided: set = set()
        self._pdm_term_off = ""
        self._step_source = SOURCE_FALLBACK
        self._sources: List[str] = []  # the source of every executed step of this scenario
        self.last_step: Optional[BeTopStep] = None

    @property
    def config(self) -> BeTopPlannerConfig:
        """:return: the configuration."""
        return self._config

    def name(self) -> str:
        """:return: planner name (``betop``, or the preset's)."""
        return self._name

    def initialize(self, initialization: PlannerInitialization) -> None:
        """Reset per-scenario state (the model stays loaded).

        Without a route (empty, or not on the map) BeTop still plans: the network does not read the
        route, so the contingency scorer goes without its PDM term (``pdm_term_off`` says why) and
        the report counts the steps (``no_route_steps``). Only ``scoring="pdm"``, which ranks by
        progress along the route, fails here; the guard then brakes at every step with the reason.

        :param initialization: map, route, goal.
        """
        self._map, self._route = initialization.map, tuple(initialization.route_roadblock_ids)
        self._scorer, self._paths, self._collided = None, None, set()
        self._station_memo = None
        pdm_mode = self._config.scoring == SCORING_PDM
        self._pdm_term_off = ""
        if pdm_mode or self._config.pdm_cost_weight > 0.0:
            try:
                if not self._route:
                    raise MapError(f"BeTop planner (pdm scoring) got an empty route for scenario '{initialization.scenario_id}'")
                self._scorer = PDMScorer(self._map, self._route, PDMScorerConfig(), self._vehicle)
            except MapError as error:
                if pdm_mode:
                    raise
                # without a route on the map (no on-route lanes, no progress reference) the
                # contingency scorer goes without its PDM term and says so in the report
                self._pdm_term_off = "no route" if not self._route else str(error)
        self._timer.reset()
        self._guard.reset()
        self.inference.reset_timing()
        self._scoring_s, self._records = [], []
        self._reasons = {k: 0 for k in self._reasons}
        self._sources = []
        self.last_step = None

    def compute_planner_trajectory(self, current_input: PlannerInput) -> Trajectory:
        """:param current_input: the scene. :return: the plan (or a brake); its source is recorded."""
        before = self._guard.count
        self._step_source = SOURCE_FALLBACK  # unless _plan gets to choose
        trajectory = super().compute_planner_trajectory(current_input)
        # a step the guard replaced (it raised, was refused, or planned blind) executes the guard's brake
        self._sources.append(SOURCE_FALLBACK if self._guard.count != before else self._step_source)
        return trajectory

    def generate_planner_report(self) -> Dict[str, object]:
        """:return: step / stage timings (mean, p95 in ms), fallback counts and reasons, last chosen plan."""
        report = self._timer.report()
        report.update(self.inference.timing_report())
        report.update(_stage_report({"scoring": self._scoring_s}))
        guard = self._guard.report()
        report.update({k: v for k, v in guard.items() if k not in ("num_fallbacks", "fallbacks")})  # kinds, blind steps, NaN agents
        reasons = dict(self._reasons)
        reasons[REASON_EXCEPTION] = int(guard["num_fallbacks"])
        records = sorted(list(guard["fallbacks"]) + self._records, key=lambda r: int(r["iteration"]))
        counts = source_counts(tuple(self._sources))
        report.update(
            {
                "num_fallbacks": int(sum(reasons.values())),
                "fallback_reasons": reasons,
                # the same counts as flat numbers, so summaries that keep only numbers (the nuPlan
                # runner report) can tell the safety net's brakes from failures
                **{f"num_{reason}_fallbacks": int(n) for reason, n in reasons.items()},
                "fallbacks": records[:MAX_RECORDED_FALLBACKS],
                "last_chosen_plan": None if self.last_step is None else int(self.last_step.chosen),
                "pdm_term_off": self._pdm_term_off,  # why the contingency scorer ran without its PDM term ("" = it did not)
                # where each executed step's plan came from, in step order, and the counts
                "plan_source_steps": list(self._sources),
                "plan_sources": counts,
                **{step_count_key(source): n for source, n in counts.items()},  # flat, for the nuPlan summary
            }
        )
        return report

    # ------------------------------------------------------------------ one step
    def _plan(self, scene: Scene) -> Trajectory:
        cfg = self._config
        out = self.inference.run(scene)
        t0 = time.perf_counter()
        try:
            if not out.is_finite():
                return self._explicit_fallback(scene, out, REASON_NON_FINITE, "network output holds non-finite values")
            raw = out.raw
            # footprint clearances: the boxes need each pose's heading and each agent's size
            pose = [0, 1, 5]  # x, y, heading
            size = raw["agent_size"]  # [1, A, 2]
            trunk_xy = raw["trunk"][..., pose]  # [1, M, t_b, 3]
            agent_xy = raw["agent_traj"][..., pose]  # [1, A, M, T, 3]
            agent_valid = raw["agent_valid"]
            # one clearance computation serves the safety net and the trunk cost
            clearance = trunk_marginal_clearance(trunk_xy, agent_xy, agent_valid, size)  # [1, M, t_b]
            if bool(imminent_collision(trunk_xy, agent_xy, agent_valid, cfg.imminent_steps, cfg.imminent_distance, size, clearance)[0]):
                return self._explicit_fallback(
                    scene,
                    out,
                    REASON_IMMINENT,
                    f"every trunk passes within {cfg.imminent_distance} m of a predicted agent within {cfg.imminent_steps} steps",
                )
            confidence = plan_confidence(raw["plan_log_probs"])  # [1, K]
            world = self._plans_world(out)  # [K, T, 3]
            if cfg.scoring == SCORING_CONTINGENCY:
                cost = plan_costs(
                    trunk_xy,
                    agent_xy,
                    agent_valid,
                    raw["branch"].shape[2],
                    cfg.repulsive_radius,
                    agent_size=size,
                    trunk_clearance=clearance,
                )
                sources = np.zeros(0, dtype=np.int64)
                line_sources, line_fits = np.zeros(0, dtype=np.int64), np.zeros(0, dtype=bool)
                if cfg.brake_candidates > 0 and self._pdm_term_on:  # their eligibility needs the PDM term
                    confidence, cost, world, sources = self._with_brake_candidates(scene, out, confidence, cost, world, agent_xy, size)
                num_model = raw["plan"].shape[1]
                if cfg.centreline_candidates > 0 and self._pdm_term_on:
                    confidence, cost, world, line_sources, line_fits = self._with_centreline_candidates(
                        scene, out, confidence, cost, world, agent_xy, size, num_model
                    )
                # one batched rollout and PDM scoring of the model's plans, the braked paths and the
                # centreline candidates together (PDM normalises progress over the whole set), then
                # the ineligible ones are masked
                rollout, pdm = self._rollout_cost(scene, out, world)
                if len(sources):
                    # a braked path is an alternative to a plan that meets an agent, not to one
                    # that leaves the road or lags: eligible only where its source collides in the
                    # PDM term's rollout (measured on val: otherwise ego stops short in zipper merges)
                    rollout[num_model : num_model + len(sources)][pdm.no_collision[sources] > 0.0] = np.inf
                if len(line_sources):
                    # a candidate that must stop where the route's lanes end (ego's lane ends, the
                    # route goes on in the next one) keeps neither the plan's timing nor its lane change
                    rollout[len(world) - len(line_sources) :][~line_fits] = np.inf
                cost = cost + torch.as_tensor(rollout, dtype=cost.dtype)[None]
                scored = contingency_scores(confidence, cost, cfg.lambda_m)
                scores, chosen, cost_np = scored.score[0].double().numpy(), int(scored.best[0]), cost[0].double().numpy()
                source = _plan_source(chosen, confidence[0], num_model, len(sources))
            else:
                scores, chosen = self._pdm_rank(scene, out, confidence[0], world)
                cost_np = np.full(len(scores), np.nan)
                source = _plan_source(chosen, confidence[0], len(world), 0)
            self._step_source = source
            self._record_step(out, world, confidence[0].double().numpy(), cost_np, scores, chosen, "", source)
            return self._trajectory(scene, world[chosen])
        finally:
            self._scoring_s.append(time.perf_counter() - t0)

    def _with_brake_candidates(
        self, scene: Scene, out: BeTopOutputs, confidence: Tensor, cost: Tensor, world: np.ndarray, agent_xy: Tensor, size: Tensor
    ) -> Tuple[Tensor, Tensor, np.ndarray, np.ndarray]:
        """Append the braked paths of the most confident plans (their source's confidence, their
        own trunk cost against the marginal predictions).

        :param confidence: [1, K]. :param cost: [1, K]. :param world: [K, T, 3].
        :param agent_xy: [1, A, M, T, 3] predictions. :param size: [1, A, 2] agent sizes.
        :return: ([1, K + E] confidence, [1, K + E] cost, [K + E, T, 3] plans, [E] source plan
            indices), E = ``brake_candidates``.
        """
        cfg, raw = self._config, out.raw
        top = torch.argsort(confidence[0], descending=True, stable=True)[: cfg.brake_candidates]  # [E]
        paths = raw["plan"][0, top].double().numpy()[..., [0, 1, 5]]  # [E, T, 3] ego frame
        braked = braked_along_path(paths, float(scene.ego_state[EgoIndex.VX]), cfg.brake_decel, DT)  # [E, T, 3]
        trunk = torch.as_tensor(braked[None, :, : raw["trunk"].shape[2]], dtype=agent_xy.dtype)  # [1, E, t_b, 3]
        clearance = trunk_marginal_clearance(trunk, agent_xy, raw["agent_valid"], size)  # [1, E, t_b]
        extra = clearance_cost(clearance, cfg.repulsive_radius).mean(-1).to(cost.dtype)  # [1, E]
        return (
            torch.cat([confidence, confidence[:, top]], 1),
            torch.cat([cost, extra], 1),
            np.concatenate([world, to_global_poses(braked, out.ego_pose)], 0),
            top.numpy(),
        )

    def _with_centreline_candidates(
        self, scene: Scene, out: BeTopOutputs, confidence: Tensor, cost: Tensor, world: np.ndarray, agent_xy: Tensor, size: Tensor, num_model: int
    ) -> Tuple[Tensor, Tensor, np.ndarray, np.ndarray, np.ndarray]:
        """Append the speed profiles of the most confident model plans driven along the route's
        centreline (their source's confidence, their own trunk cost against the marginal predictions).

        :param confidence: [1, K]. :param cost: [1, K]. :param world: [K, T, 3] (the model's
        plans first). :param agent_xy: [1, A, M, T, 3]. :param size: [1, A, 2].
        :param num_model: the model's plans among the K.
        :return: ([1, K + E] confidence, [1, K + E] cost, [K + E, T, 3] plans, [E] source plan
            indices, [E] whether the route's path holds each one's whole travel), E = ``centreline_candidates``.
        """
        cfg, raw = self._config, out.raw
        top = torch.argsort(confidence[0, :num_model], descending=True, stable=True)[: cfg.centreline_candidates]  # [E]
        lined, fits = self._along_route(scene, world[top.numpy()])  # [E, T, 3] world, [E]
        trunk = torch.as_tensor(to_local_poses(lined, out.ego_pose)[None, :, : raw["trunk"].shape[2]], dtype=agent_xy.dtype)  # [1, E, t_b, 3]
        clearance = trunk_marginal_clearance(trunk, agent_xy, raw["agent_valid"], size)  # [1, E, t_b]
        extra = clearance_cost(clearance, cfg.repulsive_radius).mean(-1).to(cost.dtype)  # [1, E]
        return (
            torch.cat([confidence, confidence[:, top]], 1),
            torch.cat([cost, extra], 1),
            np.concatenate([world, lined], 0),
            top.numpy(),
            fits,
        )

    def _along_route(self, scene: Scene, plans: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """:param plans: [E, T, 3] world poses.
        :return: ([E, T, 3] their travelled distances along the route's centreline, [E] whether it holds them)."""
        ego = scene.ego_state
        start = np.broadcast_to(ego[None, None, : EgoIndex.Y + 1], (len(plans), 1, 2))
        lengths = np.linalg.norm(np.diff(np.concatenate([start, plans[..., :2]], 1), axis=1), axis=-1).sum(-1)  # [E]
        return along_centreline(plans, ego[: EgoIndex.HEADING + 1], self._centreline(ego, float(lengths.max())))

    def _pdm_rank(self, scene: Scene, out: BeTopOutputs, confidence: Tensor, world: np.ndarray):
        """Simulate and PDM-score the most confident plans.

        :param world: [K, T, 3] every plan in the world frame (the step's own).
        :return: ([K] scores, chosen index).
        """
        cfg = self._config
        k_all = confidence.shape[0]
        top = torch.argsort(confidence, descending=True, stable=True)[: cfg.pdm_top_k].numpy()  # [N]
        pdm = self._pdm_scores(scene, out, self._tracked_states(scene, world[top], cfg.pdm_steps))  # N plans
        combined = pdm_combined_scores(torch.as_tensor(pdm.score), confidence[top].double(), cfg.pdm_confidence_weight)
        scores = np.full(k_all, -np.inf)
        scores[top] = combined.numpy()
        return scores, int(top[int(torch.argmax(combined))])

    def _pdm_scores(self, scene: Scene, out: BeTopOutputs, simulated: np.ndarray):
        """PDM's scores of simulated plans against BeTopNet's own agent forecast.

        :param simulated: [N, S + 1, EgoIndex.SIZE] tracked rollouts (the present first).
        :return: :class:`~betop_planner.metrics.pdm_scorer.PDMScores`.
        """
        cfg, ego = self._config, scene.ego_state
        steps = simulated.shape[1] - 1
        # the network's own forecast: BeTop-PDM's reversal hold, off-route mean and speed cap each
        # lost in this planner's PDM term (docs/results.md, "Retired in 0.10.0")
        forecast = forecast_from_outputs(
            out,
            scene,
            steps,
            DT,
            cfg.pdm_motion_mode,
            cfg.num_interactive,
            out.raw["branch"].shape[2],
            no_reversing=False,
            mean_off_route=False,
            cap_off_route=CAP_NONE,
        )
        observation = PDMObservation.from_forecast(forecast, ego, tuple(self._collided), cfg.pdm_observation_modes, self._vehicle)
        self._collided.update(observation.collided_track_ids)
        centreline = self._centreline(ego, float(np.abs(simulated[:, -1, :2] - ego[:2]).sum(-1).max()))
        return self._scorer.score(simulated, observation, centreline, DT)

    def _rollout_cost(self, scene: Scene, out: BeTopOutputs, world: np.ndarray) -> Tuple[np.ndarray, Optional[PDMScores]]:
        """The short-term terms of C_k on how ego would drive each plan (one tracked rollout):
        ``drivable_weight`` x its off-road share + ``pdm_cost_weight`` x (1 - its PDM score against
        BeTopNet's own forecast).

        :param world: [K, T, 3] plans.
        :return: ([K] costs, zeros when both weights are 0; the PDM scores, None when that term is off).
        """
        cfg = self._config
        cost = np.zeros(len(world))
        use_drivable = cfg.drivable_weight > 0.0 and self._map is not None
        use_pdm = self._pdm_term_on
        if not (use_drivable or use_pdm):
            return cost, None
        states = self._tracked_states(scene, world, cfg.drivable_steps)  # [K, S + 1, EgoIndex.SIZE]
        pdm = self._pdm_scores(scene, out, states) if use_pdm else None
        if use_drivable:
            # the PDM scorer has tested the same footprints against the drivable area already
            off = (
                pdm.offroad_steps[:, 1:].mean(-1)
                if pdm is not None
                else offroad_fraction(self._map, states[:, 1:, : EgoIndex.HEADING + 1], self._vehicle)
            )  # [K], the steps after the present
            cost += cfg.drivable_weight * off
        if pdm is not None:
            cost += cfg.pdm_cost_weight * (1.0 - pdm.score)
        return cost, pdm

    @property
    def _pdm_term_on(self) -> bool:
        """Whether C_k carries the PDM term this scenario (a positive weight and a route to score on)."""
        return self._config.pdm_cost_weight > 0.0 and self._scorer is not None

    def _tracked_states(self, scene: Scene, world: np.ndarray, steps: int) -> np.ndarray:
        """How ego would drive each plan: the LQR tracker + kinematic bicycle (the simulator's
        two-stage controller) from the present state, not the plan's own poses, which a tracker
        cuts or overshoots in turns.

        The plan's first ``steps`` are the reference, as PDM tracks its 4 s proposals and PDMScore
        the planner's trajectory (past the reference's end the tracker holds its last pose).

        :param world: [K, T, 3] plans. :param steps: steps rolled out (at most T).
        :return: [K, min(steps, T) + 1, EgoIndex.SIZE] states, the present first.
        """
        steps = min(steps, world.shape[1])
        ego = scene.ego_state
        present = np.broadcast_to(ego[None, None, : EgoIndex.HEADING + 1], (len(world), 1, 3))
        poses = np.concatenate([present, world[:, :steps]], 1)  # [K, steps + 1, 3]
        return rollout_lqr_bicycle(np.repeat(ego[None], len(world), 0), poses, DT, steps, DT, self._vehicle)

    def _centreline(self, ego: np.ndarray, reach: float) -> np.ndarray:
        """The route centreline around ego (the PDM scorer's progress reference), rebuilt when ego left it."""
        pose = ego[: EgoIndex.HEADING + 1]
        s_ego = self._route_station(pose, REANCHOR_DISTANCE)
        if s_ego is None:
            self._paths, self._station_memo = build_proposal_paths(self._map, self._route, pose, ProposalConfig()), None
            s_ego = self._route_station(pose, np.inf)
        centreline, _ = self._paths.route.window(s_ego - 10.0, s_ego + reach + 10.0)
        return centreline

    def _route_station(self, pose: np.ndarray, max_offset: float) -> Optional[float]:
        """Ego's station along the current route path, None when there is none or ego lies more
        than ``max_offset`` [m] from it (the path is then dropped).

        The projection onto the whole route is the costliest part of a window and a step asks for
        two windows from the same pose: the last answer is kept per pose (and forgotten with the path).
        """
        if self._paths is None:
            return None
        key = pose.tobytes()
        if self._station_memo is None or self._station_memo[0] != key:
            s, d, _ = project_points(self._paths.route.polyline, pose[:2])
            self._station_memo = (key, float(s), abs(float(d)))
        _, s_ego, offset = self._station_memo
        if offset > max_offset:
            self._paths, self._station_memo = None, None
            return None
        return s_ego

    def _plans_world(self, out: BeTopOutputs) -> np.ndarray:
        """:return: [K, T, 3] every plan's rear-axle (x, y, heading) in the world frame."""
        plan = out.raw["plan"][0].double().numpy()  # [K, T, 6] ego frame
        return to_global_poses(plan[..., [0, 1, 5]], out.ego_pose)

    def _trajectory(self, scene: Scene, plan_world: np.ndarray) -> Trajectory:
        """The present state followed by the plan's poses, with kinematics from the path."""
        ego = scene.ego_state
        poses = np.concatenate([ego[None, : EgoIndex.HEADING + 1], plan_world], 0)  # [T+1, 3]
        states = ego_states_from_poses(poses, DT, self._vehicle)
        states[0] = ego
        return Trajectory(states, scene.time_s, DT)

    def _record_step(
        self,
        out: BeTopOutputs,
        world: np.ndarray,
        confidence: np.ndarray,
        cost: np.ndarray,
        scores: np.ndarray,
        chosen: int,
        fallback: str,
        source: str = SOURCE_SAFETY_BRAKE,
    ) -> None:
        raw = out.raw
        n = len(out.agent_index)
        traj = raw["agent_traj"][0, 1 : 1 + n].double().numpy()  # [N, M, T, 6]
        pred = to_global_poses(traj[..., [0, 1, 5]], out.ego_pose)[..., :2] if n else np.zeros((0,) + traj.shape[1:3] + (2,))
        probs = torch.softmax(raw["agent_logits"][0, 1 : 1 + n].double(), -1).numpy()
        topo = torch.sigmoid(raw["topo_agent_logits"][0, 0].double()).amax(0)[1 : 1 + n].numpy()  # [N]
        self.last_step = BeTopStep(
            plans_xy=world[..., :2],
            confidence=confidence,
            cost=cost,
            scores=scores,
            chosen=int(chosen),
            predictions=pred,
            prediction_probs=probs,
            prediction_agent_index=out.agent_index.copy(),
            topology_scores=topo,
            fallback=fallback,
            source=source,
        )

    def _explicit_fallback(self, scene: Scene, out: BeTopOutputs, reason: str, detail: str) -> Trajectory:
        self._step_source = SOURCE_SAFETY_BRAKE
        self._reasons[reason] += 1
        if len(self._records) < MAX_RECORDED_FALLBACKS:
            self._records.append({"iteration": int(scene.iteration), "reason": f"{reason}: {detail}"})
        k = out.raw["plan"].shape[1]
        nan = np.full(k, np.nan)
        if reason == REASON_NON_FINITE:
            self.last_step = BeTopStep(
                np.zeros((0, 0, 2)),
                nan,
                nan,
                nan,
                -1,
                np.zeros((0, 0, 0, 2)),
                np.zeros((0, 0)),
                out.agent_index.copy(),
                np.zeros(0),
                reason,
                SOURCE_SAFETY_BRAKE,
            )
        else:
            self._record_step(out, self._plans_world(out), nan, nan, nan, -1, reason)
        return self._braking(scene)

    def _braking(self, scene: Scene) -> Trajectory:
        ego = scene.ego_state
        speed = float(ego[EgoIndex.VX]) if np.isfinite(ego[EgoIndex.VX]) else 0.0
        speeds = braking_speeds(speed, self._config.emergency_decel, NUM_FUTURE_STEPS, DT)
        return straight_line_trajectory(ego, speeds, scene.time_s, DT)


def _plan_source(chosen: int, confidence: Tensor, num_model: int, num_braked: int) -> str:
    """Where the chosen candidate came from.

    :param chosen: index of the chosen candidate (the model's plans first, then the braked paths,
        then the centreline candidates).
    :param confidence: [K] confidence of every candidate (the model's plans first).
    :param num_model: the model's plans among the K. :param num_braked: the braked paths.
    :return: one of :data:`PLAN_SOURCES`.
    """
    if chosen < num_model:
        top1 = int(torch.argsort(confidence[:num_model], descending=True, stable=True)[0])
        return SOURCE_NETWORK_TOP1 if chosen == top1 else SOURCE_NETWORK_OTHER
    return SOURCE_BRAKED if chosen < num_model + num_braked else SOURCE_CENTRELINE


def preset_config(name: str, **options: Any) -> BeTopPlannerConfig:
    """The configuration of a named preset with the caller's options on top.

    :param name: a key of :data:`PRESETS` (``betop``, ``betop_network``).
    :param options: config fields (they win over the preset's).
    :return: the configuration.
    """
    if name not in PRESETS:
        raise PlannerConfigError(f"unknown BeTop preset {name!r}; choose one of {sorted(PRESETS)}")
    known = {f.name for f in dataclasses.fields(BeTopPlannerConfig)}
    unknown = sorted(set(options) - known)
    if unknown:
        raise PlannerConfigError(f"planner '{name}' has no option(s) {unknown}; known: {sorted(known)}")
    return BeTopPlannerConfig(**{**PRESETS[name], **options})


def build_betop_planner(**options: Any) -> BeTopPlanner:
    """Registry factory of ``betop``: keyword fields of :class:`BeTopPlannerConfig`.

    :param options: config fields.
    :return: the planner (model loaded here, once).
    """
    return BeTopPlanner(preset_config("betop", **options))


def build_betop_network_planner(**options: Any) -> BeTopPlanner:
    """Registry factory of ``betop_network``: the network's own plans only (:data:`PRESETS`).

    :param options: config fields (on top of the preset).
    :return: the planner.
    """
    return BeTopPlanner(preset_config("betop_network", **options), name="betop_network")


# The inference names are re-exported: the planner's constructor takes a BeTopInference.
__all__ = [
    "BeTopInference",
    "BeTopOutputs",
    "BeTopPlanner",
    "BeTopPlannerConfig",
    "BeTopPlannerError",
    "BeTopStep",
    "NETWORK_SOURCES",
    "PLAN_SOURCES",
    "PRESETS",
    "build_betop_network_planner",
    "build_betop_planner",
    "check_model_compatible",
    "complete_undecoded_agents",
    "preset_config",
]
