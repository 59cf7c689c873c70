"""BeTop planner: contingency-branch scorer, planner step, safety net, loading; BeTop-PDM motion model."""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from model_fixtures import TINY_PLANNER_MODEL  # noqa: E402

from betop_planner.common.geometry import to_global_poses  # noqa: E402
from betop_planner.common.state import EgoIndex  # noqa: E402
from betop_planner.common.vehicle import PACIFICA  # noqa: E402
from betop_planner.features.builder import select_agents  # noqa: E402
from betop_planner.features.spec import FeatureSpec  # noqa: E402
from betop_planner.model import BeTopNet, ModelConfig  # noqa: E402
from betop_planner.model.build import betop_model_factory  # noqa: E402
from betop_planner.model.checkpoint import CheckpointError, save_checkpoint  # noqa: E402
from betop_planner.planners.baselines import PlannerConfigError  # noqa: E402
from betop_planner.planners.betop.candidates import (  # noqa: E402
    braked_along_path,  # noqa: E402
    network_candidates,
    network_plans_world,
    with_extra_candidates,
)
from betop_planner.planners.betop.config import (  # noqa: E402
    BeTopMotionModelConfig,  # noqa: E402
    BeTopPDMForecastConfig,
    BeTopPlannerConfig,
    CandidatesConfig,
    SafetyConfig,
    SelectionConfig,
    updated,
)
from betop_planner.planners.betop.cost import (  # noqa: E402
    ScoringError,
    contingency_scores,
    offroad_fraction,
    pdm_scores,  # noqa: E402
    plan_confidence,
    plan_costs,
)
from betop_planner.planners.betop.forecast import resample_poses  # noqa: E402
from betop_planner.planners.betop.inference import BeTopInference, BeTopPlannerError  # noqa: E402
from betop_planner.planners.betop.motion_model import BeTopMotionModel  # noqa: E402
from betop_planner.planners.betop.planner import BeTopPlanner  # noqa: E402
from betop_planner.planners.betop.rollout import tracked_states  # noqa: E402
from betop_planner.planners.betop.safety import imminent_collision, nearest_agent_distance  # noqa: E402
from betop_planner.planners.betop.shipped import CheckpointNotFoundError  # noqa: E402
from betop_planner.planners.betop_pdm import BeTopPDMPlanner  # noqa: E402
from betop_planner.planners.interface import PlannerInitialization, PlannerInput  # noqa: E402
from betop_planner.planners.pdm import ConstantVelocityMotionModel, PDMClosedConfig, PDMClosedPlanner  # noqa: E402
from betop_planner.planners.registry import build_planner  # noqa: E402
from betop_planner.scenarios import generate  # noqa: E402

# velocity prior: the untrained plans start at ego's speed (a random first step can imply an
# acceleration the planner guard refuses)
TINY = ModelConfig(**TINY_PLANNER_MODEL, velocity_prior=True)
# the random-init model's predictions are arbitrary; the normal path is tested with the check off
NO_IMMINENT = BeTopPlannerConfig(strict=True, safety=SafetyConfig(imminent_distance=0.0))


def pdm_of(planner, scene, out, states):
    """:return: PDM's scores of tracked rollouts as the planner's PDM term computes them."""
    cfg = planner.config
    return pdm_scores(planner.context, scene, out, states, cfg.forecast, cfg.cost.observation_modes, PACIFICA)


def tiny_model(seed: int = 0) -> BeTopNet:
    torch.manual_seed(seed)
    return BeTopNet(TINY).eval()


@pytest.fixture(scope="module")
def cut_in():
    log = generate("cut_in", 10000)
    return log, log.scene_at(10)


def init(planner, log):
    planner.initialize(PlannerInitialization(log.map, log.route_roadblock_ids, log.mission_goal, log.scenario_id))


# ------------------------------------------------------------------------------------------ scorer
def line(y: float, steps: int, speed: float = 10.0, dt: float = 0.1) -> torch.Tensor:
    """[steps, 2] points along x at height y, from the first future step."""
    t = dt * torch.arange(1, steps + 1, dtype=torch.float64)
    return torch.stack([speed * t, torch.full_like(t, y)], -1)


def two_trunk_case(agent_y: float = 10.0):
    """Trunk 0 on y=0, trunk 1 on y=10; one agent (2 modes, both) driving exactly on y=agent_y."""
    tb, t = 30, 80
    trunk = torch.stack([line(0.0, tb), line(10.0, tb)])[None]  # [1, 2, tb, 2]
    agent = line(agent_y, t)[None, None].expand(1, 2, t, 2)  # [1, Mp=2, T, 2]
    agent_xy = torch.cat([torch.zeros(1, 1, 2, t, 2, dtype=torch.float64), agent[:, None]], 1)  # [1, A=2, 2, T, 2]
    valid = torch.tensor([[True, True]])
    return trunk, agent_xy, valid


def test_scorer_prefers_confident_safe_plan_over_confident_colliding():
    trunk, agent_xy, valid = two_trunk_case()
    cost = plan_costs(trunk, agent_xy, valid, num_branches=1)
    assert cost[0, 1] == pytest.approx(1.0)  # on the agent: phi = 1 / (1 + 0)
    assert cost[0, 0] == pytest.approx(1.0 / 11.0)
    conf = plan_confidence(torch.log(torch.tensor([[0.5, 0.5]], dtype=torch.float64)))
    assert int(contingency_scores(conf, cost, 0.5).best[0]) == 0


def test_lambda_decides_between_safe_unlikely_and_colliding_likely():
    trunk, agent_xy, valid = two_trunk_case()
    cost = plan_costs(trunk, agent_xy, valid, num_branches=1)  # [1/11, 1]
    conf = plan_confidence(torch.log(torch.tensor([[0.3, 0.7]], dtype=torch.float64)))
    # safe wins iff 0.3 - l/11 > 0.7 - l, i.e. l > 0.44
    assert int(contingency_scores(conf, cost, 0.5).best[0]) == 0
    assert int(contingency_scores(conf, cost, 0.3).best[0]) == 1
    assert int(contingency_scores(conf, cost, 0.0).best[0]) == 1


def test_higher_cost_ranks_lower_monotonic():
    distances = [0.0, 0.5, 1.0, 2.0, 5.0, 20.0]
    costs = []
    for d in distances:
        trunk, agent_xy, valid = two_trunk_case(agent_y=10.0 + d)
        costs.append(float(plan_costs(trunk, agent_xy, valid, 1)[0, 1]))
    assert all(a > b for a, b in zip(costs, costs[1:]))  # nearer agent -> higher cost
    conf = torch.full((1, 4), 0.25, dtype=torch.float64)
    cost = torch.tensor([[0.3, 0.1, 0.9, 0.5]], dtype=torch.float64)
    score = contingency_scores(conf, cost, 0.5).score[0]
    assert torch.equal(torch.argsort(score, descending=True), torch.argsort(cost[0]))


def test_confidence_is_the_plan_probability():
    log_p = torch.log(torch.tensor([[0.6, 0.4]], dtype=torch.float64))
    assert torch.allclose(plan_confidence(log_p), torch.tensor([[0.6, 0.4]], dtype=torch.float64))
    cost = torch.tensor([[0.5, 0.0]], dtype=torch.float64)
    assert int(contingency_scores(plan_confidence(log_p), cost, 0.5).best[0]) == 1  # 0.6 - 0.25 < 0.4


def test_every_branch_of_a_trunk_shares_its_trunk_cost():
    trunk, agent_xy, valid = two_trunk_case()
    cost = plan_costs(trunk, agent_xy, valid, num_branches=3)  # [1, 2 trunks x 3 branches]
    torch.testing.assert_close(cost, plan_costs(trunk, agent_xy, valid, num_branches=1).repeat_interleave(3, dim=1))


def test_imminent_collision_needs_every_trunk():
    trunk, agent_xy, valid = two_trunk_case()
    assert not bool(imminent_collision(trunk, agent_xy, valid, 10, 1.0)[0])  # trunk 0 is 10 m away
    agent_xy = agent_xy.clone()
    agent_xy[0, 1, 0, :30] = trunk[0, 0]  # mode 0 on trunk 0, mode 1 on trunk 1
    assert bool(imminent_collision(trunk, agent_xy, valid, 10, 1.0)[0])
    assert not bool(imminent_collision(trunk, agent_xy, torch.tensor([[True, False]]), 10, 1.0)[0])


def _alongside_case(lateral: float, steps: int = 30, num_trunks: int = 6):
    """Every trunk drives east at 10 m/s on y = 0 (heading 0); one car (4.5 m x 1.9 m) drives beside
    it at the same speed, its centre ``lateral`` metres to the left of the ego's rear axle."""
    trunk = torch.cat([line(0.0, steps), torch.zeros(steps, 1, dtype=torch.float64)], -1)  # [tb, 3]
    trunk = trunk[None, None].expand(1, num_trunks, steps, 3)
    car = torch.cat([line(lateral, 80), torch.zeros(80, 1, dtype=torch.float64)], -1)
    car[:, 0] += 1.5  # its centre level with the ego's body centre
    agents = torch.stack([torch.zeros(80, 3, dtype=torch.float64), car])[None, :, None]  # [1, 2, 1, 80, 3]
    size = torch.tensor([[[5.176, 2.297], [4.5, 1.9]]], dtype=torch.float64)
    return trunk, agents, torch.tensor([[True, True]]), size


def test_safety_net_fires_when_every_trunk_hits_a_body_and_not_on_a_free_road():
    """2 m between the rear axle and the car's centre is a side-swipe (half widths 1.15 + 0.95): the
    footprint clearance is 0 and the net fires; the point distance (2 m > 1 m) never saw it."""
    trunk, agents, valid, size = _alongside_case(lateral=2.0)
    assert float(nearest_agent_distance(trunk, agents, valid, 10, size)[0, 0]) == 0.0
    assert bool(imminent_collision(trunk, agents, valid, 10, 0.5, size)[0])
    assert not bool(imminent_collision(trunk[..., :2], agents[..., :2], valid, 10, 1.0)[0])  # centre distance
    free = _alongside_case(lateral=10.0)
    assert not bool(imminent_collision(*free[:3], 10, 0.5, free[3])[0])
    assert not bool(imminent_collision(trunk, agents, torch.tensor([[True, False]]), 10, 0.5, size)[0])


def test_footprint_cost_grows_as_the_bodies_close_in():
    costs = []
    for lateral in (10.0, 5.0, 4.0, 3.0, 2.0):
        trunk, agents, valid, size = _alongside_case(lateral, num_trunks=1)
        costs.append(float(plan_costs(trunk, agents, valid, 1, radius=3.0, agent_size=size)[0, 0]))
    assert costs[0] == 0.0  # beyond the 3 m cut-off of clearance
    assert all(a < b for a, b in zip(costs, costs[1:])) and costs[-1] == pytest.approx(1.0)


# ------------------------------------------------------------------------------------------ planner
def test_planner_returns_valid_world_frame_trajectory(cut_in):
    log, scene = cut_in
    # without the centreline candidates, which can go farther than every plan and so move the
    # PDM term's progress normaliser (tests/test_centreline_candidates.py)
    planner = BeTopPlanner(updated(NO_IMMINENT, candidates={"centreline": 0}), model=tiny_model())
    init(planner, log)
    traj = planner.compute_planner_trajectory(PlannerInput(10, scene))
    traj.validate()
    assert traj.start_time_s == scene.time_s and traj.duration_s >= 8.0 - 1e-9
    np.testing.assert_array_equal(traj.states[0], scene.ego_state)
    step = planner.last_step
    assert step.fallback == "" and 0 <= step.chosen < TINY.num_plans
    # the scores are the paper's confidence - lambda_m x C, recomputed here from the raw outputs
    # with the footprint costs, and the chosen plan is their argmax
    raw = planner.inference.run(scene).raw
    pose = [0, 1, 5]
    cost = plan_costs(
        raw["trunk"][..., pose], raw["agent_traj"][..., pose], raw["agent_valid"], TINY.num_branches, radius=3.0, agent_size=raw["agent_size"]
    )
    # + the default drivable_weight x each plan's off-road share when tracked + pdm_cost_weight x
    # (1 - its PDM score against the model's forecast)
    out = planner.inference.run(scene)
    states = tracked_states(scene.ego_state, network_plans_world(out), 40)
    offroad = offroad_fraction(log.map, states[:, 1:, :3])
    pdm = pdm_of(planner, scene, out, states).score
    assert np.ptp(pdm) > 0, "the case must tell the plans apart by their PDM scores"
    expected = (raw["plan_log_probs"].exp() - 0.5 * cost)[0].double().numpy() - 0.5 * (2.0 * offroad + 1.0 * (1.0 - pdm))
    # the model's plans first; the default braked and centreline candidates after them
    assert len(step.scores) == TINY.num_plans + planner.config.candidates.braked + planner.config.candidates.centreline
    np.testing.assert_allclose(step.scores[: TINY.num_plans], expected, rtol=1e-6, atol=1e-6)
    assert step.chosen == int(np.argmax(expected)) and step.scores[step.chosen] >= step.scores.max()
    # states[1:] are the chosen plan's poses taken to the world frame
    plan = planner.inference.run(scene).raw["plan"][0, step.chosen].double().numpy()
    world = to_global_poses(plan[:, [0, 1, 5]], scene.ego_state[[EgoIndex.X, EgoIndex.Y, EgoIndex.HEADING]])
    np.testing.assert_allclose(traj.states[1:, :2], world[:, :2], atol=1e-9)
    np.testing.assert_allclose(step.plans_xy[step.chosen], world[:, :2], atol=1e-9)
    n = len(select_agents(scene, FeatureSpec()))
    assert step.predictions.shape == (n, TINY.num_modes, TINY.num_future, 2)
    assert step.topology_scores.shape == (n,) and ((step.topology_scores >= 0) & (step.topology_scores <= 1)).all()
    report = planner.generate_planner_report()
    assert report["num_fallbacks"] == 0 and report["last_chosen_plan"] == step.chosen
    for key in ("features_mean_ms", "inference_p95_ms", "scoring_mean_ms"):
        assert np.isfinite(report[key])


def test_pdm_scoring_mode_picks_among_the_most_confident(cut_in):
    log, scene = cut_in
    cfg = updated(NO_IMMINENT, selection={"scoring": "pdm", "pdm_top_k": 4})
    planner = BeTopPlanner(cfg, model=tiny_model())
    init(planner, log)
    planner.compute_planner_trajectory(PlannerInput(10, scene)).validate()
    step = planner.last_step
    top = np.argsort(-step.confidence, kind="stable")[:4]
    assert step.chosen in top.tolist()
    assert np.isfinite(step.scores[top]).all() and np.isneginf(np.delete(step.scores, top)).all()


def test_non_finite_weights_fall_back_to_brake(cut_in):
    log, scene = cut_in
    model = tiny_model()
    with torch.no_grad():
        next(model.parameters()).fill_(float("nan"))
    planner = BeTopPlanner(BeTopPlannerConfig(strict=True), model=model)
    init(planner, log)
    traj = planner.compute_planner_trajectory(PlannerInput(10, scene))
    traj.validate()
    speeds = traj.states[:, EgoIndex.VX]
    assert speeds[-1] < speeds[0] and (np.diff(speeds) <= 1e-9).all()
    report = planner.generate_planner_report()
    assert report["fallback_reasons"]["non_finite_output"] == 1 and report["num_fallbacks"] == 1
    assert "non_finite_output" in report["fallbacks"][0]["reason"]
    assert planner.last_step.chosen == -1


class AgentOnEveryTrunk(torch.nn.Module):
    """Wraps a model and moves agent slot 1's modes onto the ego trunks (mode m on trunk m)."""

    def __init__(self, model: BeTopNet) -> None:
        super().__init__()
        self.model = model
        self.config = model.config

    def forward(self, batch, all_layers=False):
        out = dict(self.model(batch, all_layers=all_layers))
        traj = out["agent_traj"].clone()
        tb = out["trunk"].shape[2]
        traj[:, 1, :, :tb, 0:2] = out["trunk"][..., 0:2]
        out["agent_traj"] = traj
        return out


def test_forced_imminent_collision_brakes_and_says_why(cut_in):
    log, scene = cut_in
    planner = BeTopPlanner(BeTopPlannerConfig(strict=True, safety=SafetyConfig(imminent_distance=0.5)), model=AgentOnEveryTrunk(tiny_model()))
    init(planner, log)
    planner.compute_planner_trajectory(PlannerInput(10, scene)).validate()
    report = planner.generate_planner_report()
    assert report["fallback_reasons"]["imminent_collision"] == 1
    assert report["num_imminent_collision_fallbacks"] == 1 and report["num_exception_fallbacks"] == 0
    assert "imminent_collision" in report["fallbacks"][0]["reason"]
    assert planner.last_step.fallback == "imminent_collision"
    # the same model with the check disabled plans normally
    free = BeTopPlanner(NO_IMMINENT, model=AgentOnEveryTrunk(tiny_model()))
    init(free, log)
    free.compute_planner_trajectory(PlannerInput(10, scene))
    assert free.generate_planner_report()["num_fallbacks"] == 0


def test_exceptions_are_caught_by_the_guard(cut_in):
    log, scene = cut_in
    planner = BeTopPlanner(BeTopPlannerConfig(), model=tiny_model())
    init(planner, log)
    bad = dataclasses.replace(scene, ego_history=scene.ego_history.copy())
    bad.ego_history[-1, EgoIndex.X] = np.nan
    planner.compute_planner_trajectory(PlannerInput(10, bad))
    report = planner.generate_planner_report()
    assert report["fallback_reasons"]["exception"] == 1 and "FeatureError" in report["fallbacks"][0]["reason"]


def save_tiny(path: Path, version: str = FeatureSpec().version) -> Path:
    return save_checkpoint(path, tiny_model(), dataclasses.asdict(TINY), {"note": "test"}, feature_spec_version=version)


def test_model_is_loaded_once_across_scenarios(tmp_path, cut_in):
    ckpt = save_tiny(tmp_path / "tiny.pt")
    calls = []

    def factory(config):
        calls.append(1)
        return betop_model_factory(config)

    cfg = dataclasses.replace(NO_IMMINENT, checkpoint=str(ckpt))
    planner = BeTopPlanner(cfg, model_factory=factory)
    other = generate("cut_in", 10001)
    for log in (cut_in[0], other):
        init(planner, log)
        planner.compute_planner_trajectory(PlannerInput(10, log.scene_at(10))).validate()
    assert len(calls) == 1
    assert not planner.inference.model.training


def test_loading_errors_name_the_problem(tmp_path):
    with pytest.raises(CheckpointNotFoundError, match="checkpoint"):
        BeTopPlanner(BeTopPlannerConfig(checkpoint=None))
    with pytest.raises(CheckpointNotFoundError, match="checkpoint"):
        build_planner("betop", checkpoint=None)
    missing = tmp_path / "nope.pt"
    with pytest.raises(CheckpointNotFoundError, match="nope.pt"):
        BeTopPlanner(BeTopPlannerConfig(checkpoint=str(missing)))
    with pytest.raises(CheckpointNotFoundError, match="nope.pt"):
        build_planner("betop_pdm", checkpoint=str(missing))
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="garbage.pt"):
        BeTopPlanner(BeTopPlannerConfig(checkpoint=str(garbage)))
    wrong = save_tiny(tmp_path / "old.pt", version="betop-features-v0")
    with pytest.raises(CheckpointError, match="betop-features-v0"):
        BeTopPlanner(BeTopPlannerConfig(checkpoint=str(wrong)))
    torch.manual_seed(0)
    short = BeTopNet(dataclasses.replace(TINY, num_history=11))
    with pytest.raises(BeTopPlannerError, match="num_history"):
        BeTopPlanner(model=short)
    with pytest.raises(PlannerConfigError, match="lamda"):
        build_planner("betop", lamda=0.5)
    with pytest.raises(PlannerConfigError, match="scoring"):
        BeTopPlannerConfig(selection=SelectionConfig(scoring="best"))


def test_registry_import_does_not_import_torch():
    code = "import sys, betop_planner.planners.registry as r; assert 'torch' not in sys.modules; print(r.available_planners())"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "betop" in out.stdout and "betop_pdm" in out.stdout


# ------------------------------------------------------------------------------------------ BeTop-PDM
def test_resample_poses_interpolates_and_holds():
    poses = np.zeros((3, 3))
    poses[:, 0] = [0.0, 1.0, 2.0]
    poses[:, 2] = [math.pi - 0.1, -math.pi + 0.1, -math.pi + 0.3]  # crosses the +-pi seam
    out = resample_poses(poses, 0.1, 5, 0.05)
    np.testing.assert_allclose(out[:, 0], [0.0, 0.5, 1.0, 1.5, 2.0, 2.0])
    assert abs(abs(out[1, 2]) - math.pi) < 1e-9  # halfway across the seam, not through 0


def test_motion_model_forecasts_the_selected_agents_from_their_present(cut_in):
    log, scene = cut_in
    inference = BeTopInference(tiny_model())
    sel = select_agents(scene, FeatureSpec())
    for mode in ("top1", "joint"):
        # every agent's top-1 (the mean of the off-route agents' modes: tests/test_forecast_off_route.py)
        config = BeTopMotionModelConfig(forecast=BeTopPDMForecastConfig(mode=mode, num_joint=3, mean_off_route=False))
        fc = BeTopMotionModel(inference, config).predict(scene, 40, 0.1)
        assert fc.ids.tolist() == scene.agents.ids[sel].tolist()
        assert fc.poses.shape == (len(sel), 1 if mode == "top1" else 3, 41, 3)
        present = scene.agents.states[sel, -1, :3]
        np.testing.assert_allclose(fc.poses[:, :, 0], np.broadcast_to(present[:, None], fc.poses[:, :, 0].shape))
        np.testing.assert_allclose(fc.probabilities.sum(1), 1.0)
        # step 1 is the model's first prediction in the world frame
        out = inference.run(scene)
        first = out.raw["agent_traj"][0, 1 : 1 + len(sel), :, 0].double().numpy()[..., [0, 1, 5]]
        top = out.raw["agent_logits"][0, 1 : 1 + len(sel)].argmax(-1).numpy()
        world = to_global_poses(first[np.arange(len(sel)), top][:, None], out.ego_pose)[:, 0]
        np.testing.assert_allclose(fc.most_likely().poses[:, 0, 1, :2], world[:, :2], atol=1e-9)
    near = BeTopMotionModel(inference, BeTopMotionModelConfig(forecast=BeTopPDMForecastConfig(radius=50.0))).predict(scene, 10, 0.1)
    dist = np.linalg.norm(scene.agents.states[sel, -1, :2] - scene.ego_state[:2], axis=-1)
    assert near.ids.tolist() == scene.agents.ids[sel[dist <= 50.0]].tolist()


class ConstantVelocityNet(torch.nn.Module):
    """Wraps a model and replaces its agent predictions by constant velocity along the present heading (ego frame)."""

    def __init__(self, model: BeTopNet) -> None:
        super().__init__()
        self.model = model
        self.config = model.config

    def forward(self, batch, all_layers=False):
        out = dict(self.model(batch, all_layers=all_layers))
        present = batch["agent_history"][:, :, -1].double()  # [B, A, 8]
        xy, cs, vel = present[..., 0:2], present[..., 2:4], present[..., 4:6]
        speed = vel.norm(dim=-1, keepdim=True)
        t = 0.1 * torch.arange(1, self.config.num_future + 1, dtype=torch.float64)
        path = xy[:, :, None] + t[None, None, :, None] * (cs * speed)[:, :, None]  # [B, A, T, 2]
        traj = out["agent_traj"].double().clone()
        traj[..., 0:2] = path[:, :, None]
        traj[..., 5] = torch.atan2(cs[..., 1], cs[..., 0])[:, :, None, None]
        out["agent_traj"] = traj
        return out


def test_betop_pdm_equals_pdm_closed_when_predictions_are_constant_velocity(cut_in):
    log, scene = cut_in
    cfg = PDMClosedConfig(strict=True)
    cv = PDMClosedPlanner(cfg, motion_model=ConstantVelocityMotionModel())
    init(cv, log)
    traj_cv = cv.compute_planner_trajectory(PlannerInput(10, scene))
    same = BeTopPDMPlanner(
        cfg, BeTopMotionModel(BeTopInference(ConstantVelocityNet(tiny_model())), BeTopMotionModelConfig(forecast=BeTopPDMForecastConfig(radius=50.0)))
    )
    init(same, log)
    traj_same = same.compute_planner_trajectory(PlannerInput(10, scene))
    assert same.last_step.chosen == cv.last_step.chosen
    np.testing.assert_allclose(traj_same.states, traj_cv.states, atol=1e-6)
    # the random network's own predictions are a different forecast: the observation follows it
    betop = BeTopPDMPlanner(cfg, BeTopMotionModel(BeTopInference(tiny_model()), BeTopMotionModelConfig(forecast=BeTopPDMForecastConfig(radius=50.0))))
    init(betop, log)
    betop.compute_planner_trajectory(PlannerInput(10, scene)).validate()
    fc = betop.motion_model.predict(scene, cfg.trajectory_steps, cfg.dt)
    np.testing.assert_allclose(betop.last_step.observation.poses, fc.most_likely().poses[:, 0])
    assert not np.allclose(betop.last_step.observation.poses[:, 1:, :2], same.last_step.observation.poses[:, 1:, :2])
    assert betop.name() == "betop_pdm" and "inference_mean_ms" in betop.generate_planner_report()


def test_network_runs_once_per_scene_for_planner_and_motion_model(cut_in):
    log, scene = cut_in
    inference = BeTopInference(tiny_model())
    planner = BeTopPlanner(updated(NO_IMMINENT, selection={"scoring": "pdm"}), inference=inference)
    init(planner, log)
    planner.compute_planner_trajectory(PlannerInput(10, scene))
    BeTopMotionModel(inference).predict(scene, 40, 0.1)
    assert len(inference._stage_s["inference"]) == 1


def test_joint_mode_most_likely_is_top1(cut_in):
    log, scene = cut_in
    inference = BeTopInference(tiny_model(3))
    # (with mean_off_route an off-route interactive agent has the mean in "top1", its modes in "joint";
    # cap_off_route caps both alike)
    top1 = BeTopMotionModel(inference, BeTopMotionModelConfig(forecast=BeTopPDMForecastConfig(mode="top1", mean_off_route=False))).predict(
        scene, 40, 0.1
    )
    joint_config = BeTopMotionModelConfig(forecast=BeTopPDMForecastConfig(mode="joint", num_interactive=2, num_joint=4, mean_off_route=False))
    joint = BeTopMotionModel(inference, joint_config).predict(scene, 40, 0.1)
    np.testing.assert_allclose(joint.most_likely().poses, top1.poses)
    # at most K_M agents have differing alternatives; the others repeat their top-1 future
    varies = ~np.isclose(joint.poses, joint.poses[:, :1]).all(axis=(1, 2, 3))
    assert 1 <= varies.sum() <= 2


def test_betop_pdm_brakes_on_non_finite_predictions(cut_in):
    log, scene = cut_in
    model = tiny_model()
    with torch.no_grad():
        next(model.parameters()).fill_(float("nan"))
    planner = BeTopPDMPlanner(PDMClosedConfig(), BeTopMotionModel(BeTopInference(model)))
    init(planner, log)
    planner.compute_planner_trajectory(PlannerInput(10, scene)).validate()
    report = planner.generate_planner_report()
    assert report["num_fallbacks"] == 1 and "non-finite" in report["fallbacks"][0]["reason"]


# ------------------------------------------------------------------------------------------ subset decoding
def test_undecoded_agents_get_the_constant_velocity_forecast(cut_in):
    log, scene = cut_in
    k = 2  # ego and the nearest agent; the scene has 3 agents
    full = BeTopInference(tiny_model()).run(scene)
    sub = BeTopInference(tiny_model(), num_decoded_agents=k).run(scene)
    raw, ref = sub.raw, full.raw
    a = ref["agent_valid"].shape[1]
    assert raw["agent_traj"].shape == ref["agent_traj"].shape and raw["agent_logits"].shape == ref["agent_logits"].shape
    assert raw["agent_decoded"][0].tolist() == [True] * k + [False] * (a - k)
    assert ref["agent_decoded"].all()
    # ego's plans and the decoded agents' predictions are the full decode's
    torch.testing.assert_close(raw["plan"], ref["plan"], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(raw["agent_traj"][:, :k], ref["agent_traj"][:, :k], atol=1e-5, rtol=1e-5)
    # the others: PDM-Closed's constant velocity, in the feature frame, the same in every mode
    sel = select_agents(scene, FeatureSpec())
    assert len(sel) > k
    cv = ConstantVelocityMotionModel(radius=np.inf).predict(scene, TINY.num_future, 0.1)
    rows = [cv.ids.tolist().index(track) for track in scene.agents.ids[sel[k - 1 :]]]
    local = raw["agent_traj"][0, k : 1 + len(sel), :, :, [0, 1, 5]].double().numpy()  # [S, M, T, 3]
    world = to_global_poses(local, sub.ego_pose)
    expected = np.broadcast_to(cv.poses[rows, :, 1:, :2], world[..., :2].shape)  # [S, 1, T, 2] -> [S, M, T, 2]
    np.testing.assert_allclose(world[..., :2], expected, atol=1e-4)
    assert torch.equal(raw["agent_logits"][0, k:], torch.zeros(a - k, TINY.num_modes))
    assert sub.is_finite()


def test_betop_pdm_with_ego_only_decoding_equals_pdm_closed(cut_in):
    """Decoding ego alone leaves every agent to the constant-velocity forecast: PDM-Closed's own plan."""
    log, scene = cut_in
    cfg = PDMClosedConfig(strict=True)
    cv = PDMClosedPlanner(cfg, motion_model=ConstantVelocityMotionModel())
    init(cv, log)
    traj_cv = cv.compute_planner_trajectory(PlannerInput(10, scene))
    inference = BeTopInference(tiny_model(), num_decoded_agents=1)
    betop = BeTopPDMPlanner(cfg, BeTopMotionModel(inference, BeTopMotionModelConfig(forecast=BeTopPDMForecastConfig(radius=50.0))))
    init(betop, log)
    traj = betop.compute_planner_trajectory(PlannerInput(10, scene))
    assert betop.last_step.chosen == cv.last_step.chosen
    np.testing.assert_allclose(traj.states, traj_cv.states, atol=1e-6)


def test_planner_plans_with_subset_decoding_in_both_scoring_modes(cut_in):
    log, scene = cut_in
    n = len(select_agents(scene, FeatureSpec()))
    for scoring in ("contingency", "pdm"):
        cfg = updated(NO_IMMINENT, num_decoded_agents=2, selection={"scoring": scoring})
        planner = BeTopPlanner(cfg, model=tiny_model())
        assert planner.inference.num_decoded_agents == 2
        init(planner, log)
        planner.compute_planner_trajectory(PlannerInput(10, scene)).validate()
        step = planner.last_step
        assert step.fallback == "" and step.predictions.shape == (n, TINY.num_modes, TINY.num_future, 2)
        assert np.isfinite(step.predictions).all()
    joint = BeTopMotionModel(planner.inference, BeTopMotionModelConfig(forecast=BeTopPDMForecastConfig(mode="joint", num_interactive=3, num_joint=4)))
    fc = joint.predict(scene, 40, 0.1)
    # only slot 1 is decoded: it is the one interactive agent whose futures may differ
    varies = ~np.isclose(fc.poses, fc.poses[:, :1]).all(axis=(1, 2, 3))
    assert varies.sum() <= 1 and not varies[1:].any()


@pytest.mark.parametrize("bad", [0, -1, 1.5, True])
def test_num_decoded_agents_must_be_positive(bad):
    with pytest.raises(PlannerConfigError, match="num_decoded_agents"):
        BeTopPlannerConfig(num_decoded_agents=bad)
    with pytest.raises(PlannerConfigError, match="num_decoded_agents"):
        BeTopMotionModelConfig(num_decoded_agents=bad)
    with pytest.raises(PlannerConfigError, match="num_decoded_agents"):
        BeTopInference(tiny_model(), num_decoded_agents=bad)


# ------------------------------------------------------------------ drivable-area term
def _straight_plans(ego: np.ndarray, headings_rad, speed: float = 10.0, steps: int = 40) -> np.ndarray:
    """:return: [K, steps, 3] straight rear-axle paths from ego at the given headings (world frame)."""
    t = np.arange(1, steps + 1) * 0.1
    plans = []
    for h in headings_rad:
        heading = ego[EgoIndex.HEADING] + h
        xy = ego[[EgoIndex.X, EgoIndex.Y]] + speed * t[:, None] * np.array([np.cos(heading), np.sin(heading)])
        plans.append(np.concatenate([xy, np.full((steps, 1), heading)], 1))
    return np.stack(plans)


def test_offroad_fraction_sees_a_plan_leave_the_road_and_not_one_along_it(cut_in):
    log, scene = cut_in
    plans = _straight_plans(scene.ego_state, [0.0, math.pi / 2])  # along the lane; straight across the kerb
    off = offroad_fraction(log.map, plans)
    assert off[0] == 0.0 and 0.5 < off[1] <= 1.0
    with pytest.raises(ScoringError, match="plans must be"):
        offroad_fraction(log.map, plans[..., :2])


class FannedPlans(torch.nn.Module):
    """Wraps a model and fans its plans out sideways (plan k drifts (k / (K - 1) - 0.5) x 16 m over 4 s)."""

    def __init__(self, model: BeTopNet) -> None:
        super().__init__()
        self.model, self.config = model, model.config

    def forward(self, batch, all_layers=False):
        out = dict(self.model(batch, all_layers=all_layers))
        plan = out["plan"].clone()  # [B, K, T, 6] ego frame
        k, t = plan.shape[1], plan.shape[2]
        side = (torch.arange(k, dtype=plan.dtype) / (k - 1) - 0.5) * 16.0  # [K]
        ramp = torch.clamp(torch.arange(1, t + 1, dtype=plan.dtype) / 40.0, max=1.0)  # [T]
        plan[..., 1] = plan[..., 1] + side[:, None] * ramp[None]
        out["plan"] = plan
        return out


def test_drivable_term_moves_the_choice_off_the_kerb(cut_in):
    """The off-road share of each plan's tracked rollout enters C_k with its weight; made large it decides."""
    log, scene = cut_in
    cfg = updated(NO_IMMINENT, cost={"pdm_weight": 0.0})  # the PDM term sees the kerb too
    base = BeTopPlanner(updated(cfg, cost={"drivable_weight": 0.0}), model=FannedPlans(tiny_model()))  # term off
    heavy = BeTopPlanner(updated(cfg, cost={"drivable_weight": 1e3}), model=FannedPlans(tiny_model()))
    for planner in (base, heavy):
        init(planner, log)
        planner.compute_planner_trajectory(PlannerInput(10, scene)).validate()
    world = network_plans_world(heavy.inference.run(scene))  # [K, T, 3] the plans the step scored
    tracked = tracked_states(scene.ego_state, world, 40)[:, 1:, :3]  # [K, 40, 3] as the controller would drive them
    assert tracked.shape == (TINY.num_plans, 40, 3) and not np.allclose(tracked, world[:, :40])
    off = offroad_fraction(log.map, tracked)
    assert np.ptp(off) > 0, "the case must hold plans on and off the road"
    np.testing.assert_allclose(heavy.last_step.scores, base.last_step.scores - 0.5 * 1e3 * off, atol=1e-3)  # float32
    assert off[heavy.last_step.chosen] == off.min() and off[base.last_step.chosen] > off.min()


# ------------------------------------------------------------------------------------------ 0.8.0
def test_pdm_term_moves_the_choice_to_the_best_pdm_score(cut_in):
    """(1 - PDM score) of each tracked plan enters C_k with pdm_cost_weight; made large it decides."""
    log, scene = cut_in
    cfg = updated(NO_IMMINENT, candidates={"braked": 0, "centreline": 0})  # the model's plans only
    base = BeTopPlanner(updated(cfg, cost={"pdm_weight": 0.0}), model=tiny_model())
    heavy = BeTopPlanner(updated(cfg, cost={"pdm_weight": 1e3}), model=tiny_model())
    for planner in (base, heavy):
        init(planner, log)
        planner.compute_planner_trajectory(PlannerInput(10, scene)).validate()
    out = heavy.inference.run(scene)
    pdm = pdm_of(heavy, scene, out, tracked_states(scene.ego_state, network_plans_world(out), 40)).score  # [K]
    assert np.ptp(pdm) > 0
    np.testing.assert_allclose(heavy.last_step.scores, base.last_step.scores - 0.5 * 1e3 * (1.0 - pdm), atol=1e-2)
    assert pdm[heavy.last_step.chosen] == pdm.max() and pdm[base.last_step.chosen] < pdm.max()
    # without a route the term is off rather than failing the scenario
    no_route = BeTopPlanner(NO_IMMINENT, model=tiny_model())
    no_route.initialize(PlannerInitialization(log.map, [], log.mission_goal, log.scenario_id))
    no_route.compute_planner_trajectory(PlannerInput(10, scene)).validate()
    assert no_route.generate_planner_report()["pdm_term_off"] == "no route" and heavy.generate_planner_report()["pdm_term_off"] == ""


# ------------------------------------------------------------------------------------------ 0.9.0
def test_braked_along_path_keeps_the_path_and_stops_at_the_braking_distance():
    angle = np.arange(1, 81) * 0.02  # a 20 m radius arc, 0.4 m a step, ego frame (origin = present pose)
    arc = np.stack([20 * np.sin(angle), 20 * (1 - np.cos(angle)), angle], -1)[None]  # [1, 80, 3]
    braked = braked_along_path(arc, 10.0, 3.0, 0.1)  # stops after 10^2 / (2 x 3) = 16.7 m, at 3.3 s
    radius = np.hypot(braked[0, :, 0], braked[0, :, 1] - 20.0)
    np.testing.assert_allclose(radius, 20.0, atol=0.01)  # on the path (chords of a 0.4 m step)
    travelled = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(braked[0, :, :2], axis=0), axis=-1))])
    step = np.diff(travelled)
    assert np.all(step[:-1] >= step[1:] - 1e-9), "the speed never rises"
    assert abs(travelled[-1] + np.hypot(*braked[0, 0, :2]) - 100.0 / 6.0) < 0.05
    np.testing.assert_allclose(braked[0, 40:], braked[0, -1:].repeat(40, 0))  # stopped after 3.3 s
    np.testing.assert_allclose(braked[0, :, 2], np.arctan2(braked[0, :, 0], 20.0 - braked[0, :, 1]), atol=0.01)  # tangent
    assert np.allclose(braked_along_path(arc, 0.0, 3.0, 0.1), 0.0)  # at rest: the present pose
    with pytest.raises(ScoringError, match="decel"):
        braked_along_path(arc, 10.0, 0.0, 0.1)
    with pytest.raises(ScoringError, match="plans must be"):
        braked_along_path(arc[..., :2], 10.0, 3.0, 0.1)


class WallAhead(torch.nn.Module):
    """Wraps a model: agent slot 1 is predicted to stand still in ego's path ``distance`` m ahead."""

    def __init__(self, model: BeTopNet, distance: float) -> None:
        super().__init__()
        self.model, self.config, self.distance = model, model.config, distance

    def forward(self, batch, all_layers=False):
        out = dict(self.model(batch, all_layers=all_layers))
        traj = out["agent_traj"].clone()  # [B, A, M, T, 6] ego frame
        traj[:, 1] = 0.0
        traj[:, 1, ..., 0] = self.distance
        out["agent_traj"] = traj
        return out


@pytest.mark.parametrize("bad", [-1, 1.5])
def test_brake_candidates_must_be_a_count(bad):
    with pytest.raises(PlannerConfigError, match="candidates 'braked'"):
        BeTopPlannerConfig(candidates=CandidatesConfig(braked=bad))
    with pytest.raises(PlannerConfigError, match="brake_decel"):
        BeTopPlannerConfig(candidates=CandidatesConfig(brake_decel=0.0))


def test_brake_candidates_are_scored_and_chosen_when_every_plan_meets_the_agent(cut_in):
    """With a predicted agent standing in the lane, every model plan (at ego's speed) hits it in the
    PDM term's 4 s; the braked paths stop short of it and win; without them the choice collides."""
    log, scene = cut_in
    speed = float(scene.ego_state[EgoIndex.VX])
    assert speed > 5.0
    distance = speed**2 / (2 * 3.0) + 12.0  # the braked paths stop ~8 m behind its rear
    cfg = updated(NO_IMMINENT, cost={"pdm_weight": 1e3, "drivable_weight": 0.0}, candidates={"braked": 0, "brake_decel": 3.0, "centreline": 0})
    only_model = BeTopPlanner(cfg, model=WallAhead(tiny_model(), distance))
    braking = BeTopPlanner(updated(cfg, candidates={"braked": 3}), model=WallAhead(tiny_model(), distance))
    for planner in (only_model, braking):
        init(planner, log)
        planner.compute_planner_trajectory(PlannerInput(10, scene)).validate()
    k = TINY.num_plans
    step = braking.last_step
    assert len(only_model.last_step.scores) == k and len(step.scores) == k + 3 and step.plans_xy.shape[0] == k + 3
    top = np.argsort(-step.confidence[:k], kind="stable")[:3]
    np.testing.assert_allclose(step.confidence[k:], step.confidence[top])  # each keeps its source's confidence
    np.testing.assert_allclose(step.scores[:k], only_model.last_step.scores, atol=1e-6)  # the model's plans score as before
    reach = np.linalg.norm(step.plans_xy[k:, -1] - scene.ego_state[[EgoIndex.X, EgoIndex.Y]], axis=-1)
    assert np.all(reach < speed**2 / 6.0 + 0.1)
    assert step.chosen >= k, "a braked path is chosen"
    out = braking.inference.run(scene)
    confidence = torch.as_tensor(step.confidence[None, :k])
    cands = with_extra_candidates(
        network_candidates(out, confidence, torch.zeros_like(confidence)),
        braking.context,
        scene,
        out,
        braking.config.candidates,
        out.raw["agent_traj"][..., [0, 1, 5]],
        out.raw["agent_size"],
        braking.config.cost.repulsive_radius,
    )
    full, sources = cands.world, cands.braked_sources  # [K + 3, T, 3], [3]
    pdm = pdm_of(braking, scene, out, tracked_states(scene.ego_state, full, 40)).score  # [K + 3]
    assert pdm[only_model.last_step.chosen] == 0.0 and pdm[step.chosen] > 0.3
    np.testing.assert_array_equal(sources, top)


def test_brake_candidates_stay_out_where_their_plans_do_not_collide(cut_in):
    """A braked path is eligible only where its source plan meets an agent: with the agent far
    ahead every candidate scores -inf and the step is the model-only step's; without the PDM
    term (no route) there are none."""
    log, scene = cut_in
    cfg = updated(NO_IMMINENT, cost={"pdm_weight": 1e3, "drivable_weight": 0.0}, candidates={"braked": 0, "centreline": 0})
    k = TINY.num_plans
    only_model = BeTopPlanner(cfg, model=WallAhead(tiny_model(), 500.0))
    braking = BeTopPlanner(updated(cfg, candidates={"braked": 3}), model=WallAhead(tiny_model(), 500.0))
    for planner in (only_model, braking):
        init(planner, log)
        planner.compute_planner_trajectory(PlannerInput(10, scene)).validate()
    assert np.all(np.isneginf(braking.last_step.scores[k:])) and np.isfinite(braking.last_step.scores[:k]).all()
    assert braking.last_step.chosen == only_model.last_step.chosen < k
    no_route = BeTopPlanner(updated(cfg, candidates={"braked": 3}), model=WallAhead(tiny_model(), 20.0))
    no_route.initialize(PlannerInitialization(log.map, [], log.mission_goal, log.scenario_id))
    no_route.compute_planner_trajectory(PlannerInput(10, scene)).validate()
    assert len(no_route.last_step.scores) == k
