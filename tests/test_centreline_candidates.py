"""BeTop planner: the most confident plans' speed profiles driven along the route's centreline."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from model_fixtures import TINY_PLANNER_MODEL  # noqa: E402

from betop_planner.common.state import EgoIndex  # noqa: E402
from betop_planner.common.vehicle import PACIFICA  # noqa: E402
from betop_planner.model import BeTopNet, ModelConfig  # noqa: E402
from betop_planner.planners.baselines import PlannerConfigError  # noqa: E402
from betop_planner.planners.betop.candidates import (  # noqa: E402
    along_centreline,  # noqa: E402
    along_route,
    network_plans_world,
)
from betop_planner.planners.betop.config import BeTopPlannerConfig, CandidatesConfig, CostConfig, SafetyConfig, updated  # noqa: E402
from betop_planner.planners.betop.cost import ScoringError, pdm_scores  # noqa: E402
from betop_planner.planners.betop.planner import BeTopPlanner  # noqa: E402
from betop_planner.planners.betop.rollout import tracked_states  # noqa: E402
from betop_planner.planners.interface import PlannerInitialization, PlannerInput  # noqa: E402
from betop_planner.scenarios import generate  # noqa: E402

TINY = ModelConfig(**TINY_PLANNER_MODEL, velocity_prior=True)
# untrained predictions are arbitrary: the safety net off, the PDM term decisive, no braked paths
BASE = BeTopPlannerConfig(
    strict=True,
    safety=SafetyConfig(imminent_distance=0.0),
    cost=CostConfig(pdm_weight=1e3, drivable_weight=0.0),
    candidates=CandidatesConfig(braked=0, centreline=0),
)
NUM_CANDIDATES = 3


def pdm_of(planner, scene, out, states):
    """:return: PDM's scores of tracked rollouts as the planner's PDM term computes them."""
    cfg = planner.config
    return pdm_scores(planner.context, scene, out, states, cfg.forecast, cfg.cost.observation_modes, PACIFICA)


@pytest.fixture(scope="module")
def cut_in():
    log = generate("cut_in", 10000)
    return log, log.scene_at(10)


class SidewaysPlans(torch.nn.Module):
    """Wraps a model; every plan drives at ego's speed along ego's heading and, from 1 s, drifts
    ``drift`` m sideways per second (0: straight down the lane)."""

    def __init__(self, drift: float, speed: float) -> None:
        super().__init__()
        torch.manual_seed(0)
        self.model = BeTopNet(TINY).eval()
        self.config, self.drift, self.speed = self.model.config, drift, speed

    def forward(self, batch, all_layers=False):
        out = dict(self.model(batch, all_layers=all_layers))
        plan = out["plan"].clone()  # [B, K, T, 6] ego frame
        t = torch.arange(1, plan.shape[2] + 1, dtype=plan.dtype) * 0.1  # [T]
        k = torch.arange(plan.shape[1], dtype=plan.dtype)[:, None]  # [K, 1] a little spread per plan
        plan[..., 0] = self.speed * t * (1.0 + 0.01 * k)
        plan[..., 1] = self.drift * torch.clamp(t - 1.0, min=0.0) * (1.0 + 0.01 * k)
        plan[..., 5] = torch.atan2(torch.full_like(t, self.drift) * (t > 1.0), torch.full_like(t, self.speed))
        out["plan"] = plan
        return out


def _run(cfg: BeTopPlannerConfig, model, log, scene) -> BeTopPlanner:
    planner = BeTopPlanner(cfg, model=model)
    planner.initialize(PlannerInitialization(log.map, log.route_roadblock_ids, log.mission_goal, log.scenario_id))
    planner.compute_planner_trajectory(PlannerInput(10, scene)).validate()
    return planner


def test_along_centreline_drives_each_plans_distance_on_the_route_path():
    centreline = np.stack([np.linspace(-10.0, 50.0, 61), np.zeros(61)], -1)  # [Q, 2] along x
    t = np.arange(1, 81) * 0.1
    drifting = np.stack([5.0 * t, 0.5 * t**2, np.arctan2(t, 5.0)], -1)  # leaves the line sideways
    still = np.zeros((80, 3)) + [0.0, 0.3, 0.0]  # stands 0.3 m left of the line
    plans = np.stack([drifting, still])  # [2, 80, 3] world frame
    out, fits = along_centreline(plans, np.array([0.0, 0.3, 0.0]), centreline)
    assert out.shape == (2, 80, 3)
    np.testing.assert_allclose(out[..., 1], 0.0, atol=1e-9)  # on the route's path
    np.testing.assert_allclose(out[..., 2], 0.0, atol=1e-9)  # with its heading
    path = np.concatenate([[[0.0, 0.3]], drifting[:, :2]])
    travelled = np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=-1))
    reached = np.minimum(travelled, 50.0)  # from ego's projection (x = 0), clamped at the line's end
    np.testing.assert_allclose(out[0, :, 0], reached, atol=1e-9)
    assert travelled[-1] > 50.0 and out[0, -1, 0] == 50.0
    np.testing.assert_array_equal(fits, [False, True])  # the drifting plan outruns the line's end
    np.testing.assert_allclose(out[1, :, 0], 0.0, atol=1e-9)  # a plan that stands still stays at ego's station
    with pytest.raises(ScoringError, match="plans must be"):
        along_centreline(plans[..., :2], np.zeros(3), centreline)
    with pytest.raises(ScoringError, match="centreline must be"):
        along_centreline(plans, np.zeros(3), centreline[:1])


def test_centreline_candidates_replace_plans_that_leave_the_road(cut_in):
    """Plans that drift off the road fail the PDM term's drivable area; their speed profiles on
    the route's centreline stay on it and are chosen; without the candidates the choice leaves
    the road."""
    log, scene = cut_in
    speed = float(scene.ego_state[EgoIndex.VX])
    model = SidewaysPlans(drift=4.0, speed=speed)
    only_model = _run(BASE, model, log, scene)
    lined = _run(updated(BASE, candidates={"centreline": NUM_CANDIDATES}), model, log, scene)
    k = only_model.last_step.scores.shape[0]
    step = lined.last_step
    assert step.plans_xy.shape[0] == k + NUM_CANDIDATES and step.chosen >= k, "a centreline candidate is chosen"
    np.testing.assert_allclose(step.scores[:k], only_model.last_step.scores, atol=1e-6)  # the model's plans as before
    top = np.argsort(-step.confidence[:k], kind="stable")[:NUM_CANDIDATES]
    np.testing.assert_allclose(step.confidence[k:], step.confidence[top])  # each keeps its source's confidence
    out = lined.inference.run(scene)
    world = network_plans_world(out)
    full = np.concatenate([world, along_route(lined.context, scene, world[top])[0]], 0)  # the step's candidates
    pdm = pdm_of(lined, scene, out, tracked_states(scene.ego_state, full, 40))
    assert np.all(pdm.drivable_area[top] == 0.0), "the case must have the source plans leave the road"
    assert pdm.drivable_area[step.chosen] == 1.0 and pdm.drivable_area[only_model.last_step.chosen] == 0.0
    travelled = np.linalg.norm(step.plans_xy[step.chosen, -1] - scene.ego_state[[EgoIndex.X, EgoIndex.Y]])
    assert travelled > 0.8 * speed * 8.0, "the candidate keeps its source's speed"


@pytest.mark.parametrize("short_route, eligible", [(False, True), (True, False)])
def test_centreline_candidates_eligibility(cut_in, short_route, eligible):
    """Plans straight down the lane keep to the road: the candidates are ranked with the rest
    only where the route's path holds their whole 8 s travel; on a route cut to ego's own
    roadblock every candidate scores -inf and the step is the model-only step's."""
    log, scene = cut_in
    speed = float(scene.ego_state[EgoIndex.VX])
    model = SidewaysPlans(drift=0.0, speed=speed)
    route = list(log.route_roadblock_ids)[:1] if short_route else list(log.route_roadblock_ids)
    runs = {}
    for name, cfg in (("model", BASE), ("lined", updated(BASE, candidates={"centreline": NUM_CANDIDATES}))):
        planner = BeTopPlanner(cfg, model=model)
        planner.initialize(PlannerInitialization(log.map, route, log.mission_goal, log.scenario_id))
        planner.compute_planner_trajectory(PlannerInput(10, scene)).validate()
        runs[name] = planner
    ahead = runs["lined"].context.centreline(scene.ego_state, 1e4)  # the route's path to its end, from 10 m behind ego
    length = float(np.linalg.norm(np.diff(ahead, axis=0), axis=-1).sum()) - 10.0
    assert (length < speed * 8.0) == short_route, "the case must have the plans outrun only the short route"
    only_model, lined = runs["model"].last_step, runs["lined"].last_step
    k = only_model.scores.shape[0]
    assert np.isfinite(lined.scores[:k]).all()
    assert np.isfinite(lined.scores[k:]).all() == eligible
    if not eligible:
        assert np.all(np.isneginf(lined.scores[k:])) and lined.chosen == only_model.chosen


@pytest.mark.parametrize("bad", [-1, 1.5, True])
def test_centreline_options_are_checked(bad):
    with pytest.raises(PlannerConfigError, match="candidates 'centreline'"):
        BeTopPlannerConfig(candidates=CandidatesConfig(centreline=bad))


def test_route_window_follows_ego_and_rebuilds_once_ego_leaves_the_path(cut_in):
    """The step's route window is a fresh planner's for the same pose: asked twice from one pose,
    from a pose further on, and from one beside the path, where the path is rebuilt."""
    from betop_planner.planners.betop.context import REANCHOR_DISTANCE

    log, scene = cut_in

    def planner():
        p = BeTopPlanner(BASE, model=SidewaysPlans(drift=0.0, speed=5.0))
        p.initialize(PlannerInitialization(log.map, log.route_roadblock_ids, log.mission_goal, log.scenario_id))
        return p

    kept = planner()
    ego = scene.ego_state.copy()
    first = kept.context.centreline(ego, 30.0)
    paths = kept.context._paths
    assert np.array_equal(kept.context.centreline(ego, 50.0)[: len(first)], first)
    heading = ego[EgoIndex.HEADING]
    ahead, beside = ego.copy(), ego.copy()
    ahead[[EgoIndex.X, EgoIndex.Y]] += 6.0 * np.array([np.cos(heading), np.sin(heading)])
    beside[[EgoIndex.X, EgoIndex.Y]] += (REANCHOR_DISTANCE + 2.0) * np.array([-np.sin(heading), np.cos(heading)])
    for pose, rebuilt in ((ahead, False), (beside, True)):
        window = kept.context.centreline(pose, 30.0)
        assert (kept.context._paths is not paths) == rebuilt
        assert np.array_equal(window, planner().context.centreline(pose, 30.0))
