"""BeTopNet's forecast of the vehicles outside ego's route lane: the mean of their modes (``mean_off_route``)."""

from __future__ import annotations

import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from model_fixtures import TINY_MODEL, HeadingPathNet  # noqa: E402

from betop_planner.common.state import AgentType  # noqa: E402
from betop_planner.model import BeTopNet, ModelConfig  # noqa: E402
from betop_planner.planners.betop.config import BeTopMotionModelConfig, BeTopPDMForecastConfig  # noqa: E402
from betop_planner.planners.betop.forecast import mode_mean, on_route_agents  # noqa: E402
from betop_planner.planners.betop.inference import BeTopInference  # noqa: E402
from betop_planner.planners.betop.motion_model import BeTopMotionModel  # noqa: E402
from betop_planner.scenarios import generate  # noqa: E402

# mode m of every agent drives on along its present heading at SPEED_FACTORS[m] x its speed,
# with the probabilities softmax(LOGITS): the top-1 is the fastest mode
SPEED_FACTORS = (0.0, 0.5, 1.0, 1.5, 2.0, 3.0)
LOGITS = (0.0, 0.2, 0.4, 0.6, 0.8, 1.2)


def test_mode_mean_weights_positions_and_averages_headings_on_the_circle():
    poses = np.zeros((1, 2, 2, 3))  # [N, M, T+1, 3]
    poses[0, 0, 1] = (0.0, 0.0, math.pi - 0.1)
    poses[0, 1, 1] = (4.0, 8.0, -math.pi + 0.1)  # the same direction as mode 0, across the wrap
    mean = mode_mean(poses, np.array([[0.25, 0.75]]))
    np.testing.assert_allclose(mean[0, 1, :2], (3.0, 6.0))
    # the circular mean lies between the two headings near +-pi, not near 0 as their plain mean would
    assert abs(abs(mean[0, 1, 2]) - math.pi) < 0.1


def test_the_leader_is_on_ego_s_route_lane_and_the_left_lane_is_not():
    log = generate("zipper_merge", 10000)
    scene = log.scene_at(0)
    ids = list(scene.agents.ids)
    present = scene.agents.states[:, -1, :3]
    on = on_route_agents(scene, present)
    assert on[ids.index("ego_lane_lead")]
    left = [i for i, name in enumerate(ids) if name.startswith("left_")]
    assert left and not on[left].any()


def _travel(poses: np.ndarray, present: np.ndarray) -> np.ndarray:
    """[N] distance from the present pose to the last forecast pose along the present heading."""
    d = poses[:, -1, :2] - present[:, :2]
    return d[:, 0] * np.cos(present[:, 2]) + d[:, 1] * np.sin(present[:, 2])


def test_agents_off_ego_s_lane_get_the_mean_of_their_modes_and_its_leader_keeps_the_top_1():
    log = generate("zipper_merge", 10000)
    scene = log.scene_at(10)
    torch.manual_seed(0)
    net = HeadingPathNet(BeTopNet(ModelConfig(**TINY_MODEL)).eval(), SPEED_FACTORS, LOGITS)
    inference = BeTopInference(net)
    horizon = net.config.num_future
    top1 = BeTopMotionModel(inference, BeTopMotionModelConfig(forecast=BeTopPDMForecastConfig(mean_off_route=False, cap_off_route="none"))).predict(
        scene, horizon, 0.1
    )
    mixed = BeTopMotionModel(inference, BeTopMotionModelConfig(forecast=BeTopPDMForecastConfig(cap_off_route="none"))).predict(scene, horizon, 0.1)
    sel = [list(scene.agents.ids).index(i) for i in top1.ids]
    present = scene.agents.states[sel, -1, :3]
    speed = np.maximum(np.hypot(scene.agents.states[sel, -1, 3], scene.agents.states[sel, -1, 4]), 1.0)
    on = on_route_agents(scene, present)
    assert on.any() and (~on).any()
    horizon_s = 0.1 * horizon
    p = np.exp(LOGITS) / np.exp(LOGITS).sum()
    # without the option every agent drives its fastest (top-1) mode
    np.testing.assert_allclose(_travel(top1.poses[:, 0], present), SPEED_FACTORS[-1] * speed * horizon_s, atol=0.05)
    # with it the agents in ego's lane still do, the others travel the probability-weighted mean
    np.testing.assert_array_equal(mixed.poses[on], top1.poses[on])
    expected = float(np.dot(p, SPEED_FACTORS)) * speed[~on] * horizon_s
    np.testing.assert_allclose(_travel(mixed.poses[~on, 0], present[~on]), expected, atol=0.05)
    assert (expected < SPEED_FACTORS[-1] * speed[~on] * horizon_s - 1.0).all()


@pytest.mark.parametrize(
    "scenario_type, iteration, kept", [("pedestrian_crossing", 10, AgentType.PEDESTRIAN), ("cyclist_alongside", 80, AgentType.BICYCLE)]
)
def test_pedestrians_and_cyclists_off_ego_s_lane_keep_their_top_1(scenario_type, iteration, kept):
    # the mean of a crossing pedestrian's modes is one that half crosses: only vehicles get the mean
    log = generate(scenario_type, 10000)
    scene = log.scene_at(iteration)
    torch.manual_seed(0)
    net = HeadingPathNet(BeTopNet(ModelConfig(**TINY_MODEL)).eval(), SPEED_FACTORS, LOGITS)
    inference = BeTopInference(net)
    top1 = BeTopMotionModel(inference, BeTopMotionModelConfig(forecast=BeTopPDMForecastConfig(mean_off_route=False, cap_off_route="none"))).predict(
        scene, 40, 0.1
    )
    mixed = BeTopMotionModel(inference, BeTopMotionModelConfig(forecast=BeTopPDMForecastConfig(cap_off_route="none"))).predict(scene, 40, 0.1)
    sel = [list(scene.agents.ids).index(i) for i in top1.ids]
    off = ~on_route_agents(scene, scene.agents.states[sel, -1, :3])
    kind = top1.types == int(kept)
    assert (off & kind).any()
    np.testing.assert_array_equal(mixed.poses[kind], top1.poses[kind])
    vehicles_off = off & (top1.types == int(AgentType.VEHICLE))
    if vehicles_off.any():  # the mechanism is on: off-route vehicles do move to the mean
        assert not np.allclose(mixed.poses[vehicles_off], top1.poses[vehicles_off])
