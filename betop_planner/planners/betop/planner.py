"""The BeTop planner: BeTopNet's branched ego plans ranked by the contingency-branch scorer.

Each step runs the stages in order, over the scenario's context (``context.py``, built in
``initialize()``):

1. **inference** (``inference.py``): scene -> features -> batch of one -> BeTopNet -> M x M_J full
   8 s ego plans, agent predictions and topology;
2. **safety** (``safety.py``): a non-finite output, or every trunk about to meet an agent, brakes;
3. **candidates** (``candidates.py``): the network's plans, then the braked and centreline ones;
4. **rollout** (``rollout.py``): each candidate tracked by the LQR + bicycle controller;
5. **cost** (``cost.py``): C_k = trunk cost + drivable and PDM terms of the rollout;
6. **selection** (``selection.py``): confidence - lambda_m C_k over the eligible candidates, or the
   authors' PDM ranking.

The output is the chosen candidate as rear-axle states at 0.1 s (states[0] = the present ego
state, then its 80 future steps; velocities and accelerations from the path,
``common/kinematics.ego_states_from_poses``). Any exception in a step is caught by
:class:`~betop_planner.planners.fallback.FallbackGuard` (unless ``strict``), which brakes and records it.

The model is loaded once per planner (constructor), on CPU unless ``device`` says otherwise, in
eval mode, and run under ``torch.inference_mode()``.
"""

from __future__ import annotations

import time
from typing import Any, Dict, List, Optional

import numpy as np
import torch
from torch import nn

from betop_planner.common.kinematics import ego_states_from_poses
from betop_planner.common.state import DT, EgoIndex
from betop_planner.common.vehicle import PACIFICA, VehicleParameters
from betop_planner.features.spec import FeatureSpec
from betop_planner.maps.map_model import RoadMap
from betop_planner.model.build import betop_model_factory
from betop_planner.model.costs import trunk_marginal_clearance
from betop_planner.planners.baselines import PlannerConfigError, StepTimer
from betop_planner.planners.betop.candidates import POSE, network_candidates, network_plans_world, with_extra_candidates
from betop_planner.planners.betop.config import PRESETS, SCORING_CONTINGENCY, SCORING_PDM, BeTopPlannerConfig, preset_config
from betop_planner.planners.betop.context import ScenarioContext
from betop_planner.planners.betop.cost import pdm_term_on, plan_confidence, plan_costs, rollout_cost, rollout_terms_on
from betop_planner.planners.betop.inference import BeTopInference, BeTopOutputs, ModelFactory, stage_report
from betop_planner.planners.betop.rollout import tracked_states
from betop_planner.planners.betop.safety import (
    REASON_IMMINENT,
    REASON_NON_FINITE,
    SafetyRecord,
    braking_trajectory,
    imminent_collision,
    imminent_detail,
)
from betop_planner.planners.betop.selection import Selection, select_contingency, select_pdm
from betop_planner.planners.betop.step_record import BeTopStep, non_finite_record, step_record
from betop_planner.planners.fallback import FallbackGuard, GuardedPlanner
from betop_planner.planners.interface import PlannerInitialization, PlannerInput
from betop_planner.planners.plan_sources import SOURCE_FALLBACK, SOURCE_SAFETY_BRAKE, source_counts, step_count_key
from betop_planner.scene import Scene
from betop_planner.trajectory import Trajectory


class BeTopPlanner(GuardedPlanner):
    """BeTopNet planner with the contingency-branch scorer (see the module docstring).

    :param config: planner configuration.
    :param model: a BeTopNet to use instead of loading ``config.checkpoint`` (tests, notebooks).
    :param inference: a shared model runner (wins over ``model`` and ``checkpoint``).
    :param spec: feature sizes.
    :param model_factory: config dict -> fresh model, used to load the checkpoint.
    :param vehicle: ego geometry.
    :param name: the planner's name in results (a key of :data:`~betop_planner.planners.betop.config.PRESETS`).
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
        self._config = cfg = config or BeTopPlannerConfig()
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
        self._context = ScenarioContext()
        self._map: Optional[RoadMap] = None  # the context's, read by GuardedPlanner (None before initialize)
        self._safety = SafetyRecord()
        self._scoring_s: List[float] = []
        self._step_source = SOURCE_FALLBACK
        self._sources: List[str] = []  # the source of every executed step of this scenario
        self.last_step: Optional[BeTopStep] = None

    @property
    def config(self) -> BeTopPlannerConfig:
        """:return: the configuration."""
        return self._config

    @property
    def context(self) -> ScenarioContext:
        """:return: this scenario's context (map, route, PDM scorer, route centreline)."""
        return self._context

    def name(self) -> str:
        """:return: planner name (``betop``, or the preset's)."""
        return self._name

    def initialize(self, initialization: PlannerInitialization) -> None:
        """Reset per-scenario state (the model stays loaded).

        Without a route (empty, or not on the map) BeTop still plans: the network does not read the
        route, so the contingency scorer goes without its PDM term (``pdm_term_off`` says why) and
        the report counts the steps (``no_route_steps``). Only ``selection.scoring="pdm"``, which
        ranks by progress along the route, fails here; the guard then brakes at every step with the reason.

        :param initialization: map, route, goal.
        """
        pdm_selection = self._config.selection.scoring == SCORING_PDM
        needs_scorer = pdm_selection or self._config.cost.pdm_weight > 0.0
        self._context, self._map = ScenarioContext(), None  # a failed build must not leave the last scenario's behind
        self._context = ScenarioContext.build(initialization, needs_scorer, pdm_selection, self._vehicle)
        self._map = self._context.road_map
        self._timer.reset()
        self._guard.reset()
        self.inference.reset_timing()
        self._safety.reset()
        self._scoring_s, self._sources = [], []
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
        """:return: step / stage timings (mean, p95 in ms), fallback counts and reasons, last chosen plan, plan sources."""
        report = self._timer.report()
        report.update(self.inference.timing_report())
        report.update(stage_report({"scoring": self._scoring_s}))
        guard = self._guard.report()
        report.update({k: v for k, v in guard.items() if k not in ("num_fallbacks", "fallbacks")})  # kinds, blind steps, NaN agents
        counts = source_counts(tuple(self._sources))
        report.update(
            {
                **self._safety.report(guard),
                "last_chosen_plan": None if self.last_step is None else int(self.last_step.chosen),
                "pdm_term_off": self._context.pdm_term_off,  # why the contingency scorer ran without its PDM term ("" = it did not)
                # where each executed step's plan came from, in step order, and the counts
                "plan_source_steps": list(self._sources),
                "plan_sources": counts,
                **{step_count_key(source): n for source, n in counts.items()},  # flat, for the nuPlan summary
            }
        )
        return report

    # ------------------------------------------------------------------ one step
    def _plan(self, scene: Scene) -> Trajectory:
        cfg, ctx = self._config, self._context
        out = self.inference.run(scene)
        t0 = time.perf_counter()
        try:
            if not out.is_finite():
                return self._brake(scene, out, REASON_NON_FINITE, "network output holds non-finite values")
            raw = out.raw
            # footprint clearances: the boxes need each pose's heading and each agent's size
            size = raw["agent_size"]  # [1, A, 2]
            trunk_xy = raw["trunk"][..., POSE]  # [1, M, t_b, 3]
            agent_xy = raw["agent_traj"][..., POSE]  # [1, A, M, T, 3]
            # one clearance computation serves the safety net and the trunk cost
            clearance = trunk_marginal_clearance(trunk_xy, agent_xy, raw["agent_valid"], size)  # [1, M, t_b]
            safety = cfg.safety
            if bool(imminent_collision(trunk_xy, agent_xy, raw["agent_valid"], safety.imminent_steps, safety.imminent_distance, size, clearance)[0]):
                return self._brake(scene, out, REASON_IMMINENT, imminent_detail(safety.imminent_distance, safety.imminent_steps))
            confidence = plan_confidence(raw["plan_log_probs"])  # [1, K]
            if cfg.selection.scoring == SCORING_CONTINGENCY:
                cost = plan_costs(trunk_xy, agent_xy, raw["agent_valid"], raw["branch"].shape[2], cfg.cost.repulsive_radius, size, clearance)
                cands = network_candidates(out, confidence, cost)
                if pdm_term_on(ctx, cfg.cost):  # the extra sources' eligibility needs the PDM term
                    cands = with_extra_candidates(cands, ctx, scene, out, cfg.candidates, agent_xy, size, cfg.cost.repulsive_radius)
                # one batched rollout and PDM scoring of every candidate together (PDM normalises
                # progress over the whole set), then the ineligible ones are masked
                states = (
                    tracked_states(scene.ego_state, cands.world, cfg.cost.rollout_steps, self._vehicle) if rollout_terms_on(ctx, cfg.cost) else None
                )
                rollout, pdm = rollout_cost(ctx, scene, out, states, len(cands.world), cfg.cost, cfg.forecast, self._vehicle)
                chosen: Selection = select_contingency(cands, rollout, cands.ineligible(pdm), cfg.cost.lambda_m)
            else:
                cands = network_candidates(out, confidence, torch.full_like(confidence, float("nan")))  # the PDM ranking reads no trunk cost
                chosen = select_pdm(cands, ctx, scene, out, cfg, self._vehicle)
            self._step_source = chosen.source
            conf = cands.confidence[0].double().numpy()
            self.last_step = step_record(out, cands.world, conf, chosen.cost, chosen.scores, chosen.chosen, "", chosen.source)
            return self._trajectory(scene, cands.world[chosen.chosen])
        finally:
            self._scoring_s.append(time.perf_counter() - t0)

    def _trajectory(self, scene: Scene, plan_world: np.ndarray) -> Trajectory:
        """The present state followed by the plan's poses, with kinematics from the path."""
        ego = scene.ego_state
        poses = np.concatenate([ego[None, : EgoIndex.HEADING + 1], plan_world], 0)  # [T+1, 3]
        states = ego_states_from_poses(poses, DT, self._vehicle)
        states[0] = ego
        return Trajectory(states, scene.time_s, DT)

    def _brake(self, scene: Scene, out: BeTopOutputs, reason: str, detail: str) -> Trajectory:
        """The safety net's brake, counted and recorded with its reason."""
        self._step_source = SOURCE_SAFETY_BRAKE
        self._safety.add(int(scene.iteration), reason, detail)
        if reason == REASON_NON_FINITE:
            self.last_step = non_finite_record(out, reason)
        else:
            nan = np.full(out.raw["plan"].shape[1], np.nan)
            self.last_step = step_record(out, network_plans_world(out), nan, nan, nan, -1, reason)
        return self._braking(scene)

    def _braking(self, scene: Scene) -> Trajectory:
        """:return: the straight brake (the safety net's and the guard's)."""
        return braking_trajectory(scene, self._config.safety.emergency_decel)


def build_betop_planner(**options: Any) -> BeTopPlanner:
    """Registry factory of ``betop``: keyword fields of :class:`BeTopPlannerConfig` (nested ones as mappings).

    :param options: config fields.
    :return: the planner (model loaded here, once).
    """
    return BeTopPlanner(preset_config("betop", **options))


def build_betop_network_planner(**options: Any) -> BeTopPlanner:
    """Registry factory of ``betop_network``: the network's own plans only (``config.PRESETS``).

    :param options: config fields (merged over the preset's).
    :return: the planner.
    """
    return BeTopPlanner(preset_config("betop_network", **options), name="betop_network")
