"""BeTopNet's forecast of the vehicles outside ego's route lane held to their present speed (``cap_off_route``)."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from model_fixtures import TINY_MODEL, HeadingPathNet  # noqa: E402

from betop_planner.model import BeTopNet, ModelConfig  # noqa: E402
from betop_planner.planners.baselines import PlannerConfigError  # noqa: E402
from betop_planner.planners.betop import cost as betop_module  # noqa: E402
from betop_planner.planners.betop.config import (  # noqa: E402
    BeTopMotionModelConfig,  # noqa: E402
    BeTopPDMForecastConfig,
    BeTopPlannerConfig,
    SafetyConfig,
)
from betop_planner.planners.betop.forecast import cap_speed, on_route_agents  # noqa: E402
from betop_planner.planners.betop.inference import BeTopInference  # noqa: E402
from betop_planner.planners.betop.motion_model import BeTopMotionModel  # noqa: E402
from betop_planner.planners.betop.planner import BeTopPlanner  # noqa: E402
from betop_planner.planners.interface import PlannerInitialization, PlannerInput  # noqa: E402
from betop_planner.scenarios import generate  # noqa: E402

SPEED_FACTORS = (0.0, 0.5, 1.0, 1.5, 2.0, 3.0)
LOGITS = (0.0, 0.2, 0.4, 0.6, 0.8, 1.2)


def _arc(poses: np.ndarray) -> np.ndarray:
    """[N, T+1] arc length along each forecast."""
    seg = np.linalg.norm(np.diff(poses[..., :2], axis=-2), axis=-1)
    return np.concatenate([np.zeros((len(poses), 1)), np.cumsum(seg, axis=-1)], axis=-1)


def test_cap_speed_retimes_an_accelerating_path_and_keeps_its_shape():
    t = 0.1 * np.arange(41)  # [T+1]
    # a quarter circle of radius 20 m driven at 5 m/s accelerating at 2 m/s^2
    s = 5.0 * t + t**2
    angle = s / 20.0
    poses = np.stack([20.0 * np.sin(angle), 20.0 - 20.0 * np.cos(angle), angle], axis=-1)[None]  # [1, T+1, 3]
    capped = cap_speed(poses, np.array([5.0]), 0.1)
    arc = _arc(capped)[0]
    np.testing.assert_allclose(arc, 5.0 * t, rtol=0.0, atol=0.05)  # now at the present speed
    # every capped pose lies on the original circle, heading along it
    radius = np.hypot(capped[0, :, 0], capped[0, :, 1] - 20.0)
    np.testing.assert_allclose(radius, 20.0, atol=0.02)
    np.testing.assert_allclose(capped[0, :, 2], np.arctan2(capped[0, :, 0], 20.0 - capped[0, :, 1]), atol=0.02)


def test_cap_speed_leaves_slower_and_standing_forecasts_alone():
    t = 0.1 * np.arange(21)
    braking = np.stack([8.0 * t - t**2, np.zeros_like(t), np.zeros_like(t)], axis=-1)  # slows from 8 m/s
    standing = np.zeros_like(braking)
    poses = np.stack([braking, standing])
    np.testing.assert_array_equal(cap_speed(poses, np.array([8.0, 0.0]), 0.1), poses)


def test_cap_speed_holds_a_vehicle_that_stands_still_now():
    t = 0.1 * np.arange(21)
    starting = np.stack([t**2, np.zeros_like(t), np.zeros_like(t)], axis=-1)[None]  # starts from 0 m/s
    np.testing.assert_allclose(cap_speed(starting, np.array([0.0]), 0.1), 0.0)


def _forecasts(horizon: int, *caps: str):
    """The zipper-merge scene and its forecast under each ``cap_off_route`` (modes at SPEED_FACTORS x speed)."""
    scene = generate("zipper_merge", 10000).scene_at(10)
    torch.manual_seed(0)
    inference = BeTopInference(HeadingPathNet(BeTopNet(ModelConfig(**TINY_MODEL)).eval(), SPEED_FACTORS, LOGITS))
    return scene, [
        BeTopMotionModel(inference, BeTopMotionModelConfig(forecast=BeTopPDMForecastConfig(cap_off_route=c))).predict(scene, horizon, 0.1)
        for c in caps
    ]


def test_vehicles_off_ego_s_lane_go_no_faster_than_now_and_the_lane_keeps_its_forecast():
    horizon = ModelConfig(**TINY_MODEL).num_future
    scene, (plain, capped) = _forecasts(horizon, "none", "all")
    sel = [list(scene.agents.ids).index(i) for i in plain.ids]
    on = on_route_agents(scene, scene.agents.states[sel, -1, :3])
    speed = np.hypot(scene.agents.states[sel, -1, 3], scene.agents.states[sel, -1, 4])  # [N]
    assert on.any() and (~on).any()
    np.testing.assert_array_equal(capped.poses[on], plain.poses[on])  # leaders and followers untouched
    horizon_s = 0.1 * horizon
    # the mean of the modes drives 1.6 x the present speed; capped it covers the present speed's distance
    moving = ~on & (speed > 1.0)
    assert moving.any()
    np.testing.assert_allclose(_arc(capped.poses[moving, 0])[:, -1], speed[moving] * horizon_s, rtol=0.02)
    assert (_arc(plain.poses[moving, 0])[:, -1] > 1.3 * speed[moving] * horizon_s).all()


def test_ahead_caps_only_the_vehicles_ahead_of_ego_and_keeps_those_behind():
    scene, (plain, every, ahead) = _forecasts(40, "none", "all", "ahead")
    sel = [list(scene.agents.ids).index(i) for i in plain.ids]
    present = scene.agents.states[sel, -1, :3]
    ego = scene.ego_state
    front = (present[:, 0] - ego[0]) * np.cos(ego[2]) + (present[:, 1] - ego[1]) * np.sin(ego[2]) > 0.0
    changed = ~np.all(np.isclose(every.poses, plain.poses), axis=(1, 2, 3))  # [N] the agents "all" caps
    assert (changed & front).any() and (changed & ~front).any()
    np.testing.assert_array_equal(ahead.poses[front], every.poses[front])
    np.testing.assert_array_equal(ahead.poses[~front], plain.poses[~front])


def test_cap_off_route_must_name_a_mode():
    with pytest.raises(PlannerConfigError, match="cap_off_route"):
        BeTopMotionModelConfig(forecast=BeTopPDMForecastConfig(cap_off_route="yes"))


def test_the_betop_planner_s_pdm_term_scores_against_the_network_s_own_forecast(monkeypatch):
    # the BeTop planner's PDM term (C_k) reads the network's top-1 forecast as it is: no cap, no
    # off-route mean, no reversal hold (each lost there: docs/results.md, "Retired in 0.10.0"),
    # so the off-route vehicles it scores against keep their 1.6 x speed-up
    log = generate("zipper_merge", 10000)
    scene = log.scene_at(10)
    seen = []
    real = betop_module.forecast_from_outputs

    def recording(*args, **kwargs):
        forecast = real(*args, **kwargs)
        seen.append(forecast)
        return forecast

    monkeypatch.setattr(betop_module, "forecast_from_outputs", recording)
    torch.manual_seed(0)
    inference = BeTopInference(HeadingPathNet(BeTopNet(ModelConfig(**TINY_MODEL)).eval(), SPEED_FACTORS, LOGITS))
    planner = BeTopPlanner(BeTopPlannerConfig(safety=SafetyConfig(imminent_distance=0.0)), inference=inference)
    planner.initialize(PlannerInitialization(log.map, log.route_roadblock_ids, log.mission_goal, log.scenario_id))
    planner.compute_planner_trajectory(PlannerInput(10, scene)).validate()
    (scored,) = seen
    horizon = scored.poses.shape[2] - 1
    plain = BeTopMotionModel(
        inference, BeTopMotionModelConfig(forecast=BeTopPDMForecastConfig(no_reversing=False, mean_off_route=False, cap_off_route="none"))
    )
    np.testing.assert_array_equal(scored.poses, plain.predict(scene, horizon, 0.1).poses)
    sel = [list(scene.agents.ids).index(i) for i in scored.ids]
    on = on_route_agents(scene, scene.agents.states[sel, -1, :3])
    speed = np.hypot(scene.agents.states[sel, -1, 3], scene.agents.states[sel, -1, 4])
    moving = ~on & (speed > 1.0)
    assert moving.any()
    assert (_arc(scored.poses[moving, 0])[:, -1] > 1.3 * speed[moving] * 0.1 * horizon).all()
