"""BeTopNet's agent forecasts held where they go back along the heading (``no_reversing``)."""

from __future__ import annotations

import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from model_fixtures import TINY_MODEL, HeadingPathNet  # noqa: E402

from betop_planner.common.state import AgentType  # noqa: E402
from betop_planner.features.builder import select_agents  # noqa: E402
from betop_planner.features.spec import FeatureSpec  # noqa: E402
from betop_planner.model import BeTopNet, ModelConfig  # noqa: E402
from betop_planner.planners.baselines import PlannerConfigError  # noqa: E402
from betop_planner.planners.betop.config import BeTopMotionModelConfig, BeTopPDMForecastConfig  # noqa: E402
from betop_planner.planners.betop.forecast import FORWARD_ONLY_TYPES, hold_reversals  # noqa: E402
from betop_planner.planners.betop.inference import BeTopInference  # noqa: E402
from betop_planner.planners.betop.motion_model import BeTopMotionModel  # noqa: E402
from betop_planner.scenarios import generate  # noqa: E402


def _poses_along(stations, heading: float) -> np.ndarray:
    """[1, 1, S, 3] poses at the given stations along a fixed heading from the origin."""
    s = np.asarray(stations, dtype=np.float64)
    out = np.zeros((1, 1, len(s), 3))
    out[0, 0, :, 0], out[0, 0, :, 1], out[0, 0, :, 2] = s * math.cos(heading), s * math.sin(heading), heading
    return out


def test_a_forecast_that_goes_back_holds_its_farthest_pose_until_it_passes_it():
    heading = 2.0  # any heading: the travel is measured along it
    poses = _poses_along([0.0, 1.0, 2.0, 2.5, 2.3, 2.0, 2.4, 2.6, 2.6, 2.2], heading)
    held = hold_reversals(poses, np.array([True]))
    expected = _poses_along([0.0, 1.0, 2.0, 2.5, 2.5, 2.5, 2.5, 2.6, 2.6, 2.6], heading)
    np.testing.assert_allclose(held, expected, atol=1e-12)
    # the agents not asked for, and a forecast that only moves forward, come back unchanged
    np.testing.assert_array_equal(hold_reversals(poses, np.array([False])), poses)
    forward = _poses_along([0.0, 0.5, 0.5, 1.5, 3.0], heading)
    np.testing.assert_array_equal(hold_reversals(forward, np.array([True])), forward)


def test_a_vehicle_forecast_to_back_into_its_follower_is_held_at_its_present_pose():
    # a stopped vehicle predicted to drift backwards along its heading (what the shipped model does
    # to waiting vehicles): held, it stays where it is
    poses = _poses_along(-0.1 * np.arange(41), 0.3)
    held = hold_reversals(poses, np.array([True]))
    np.testing.assert_allclose(held, np.broadcast_to(poses[:, :, :1], poses.shape))


@pytest.mark.parametrize(
    "scenario_type, other", [("pedestrian_crossing", AgentType.PEDESTRIAN), ("parked_vehicle_pass", AgentType.STATIC), ("cyclist_alongside", None)]
)
def test_motion_model_holds_vehicles_and_cyclists_the_network_sends_backwards(scenario_type, other):
    log = generate(scenario_type, 10000)
    scene = log.scene_at(10)
    sel = select_agents(scene, FeatureSpec())
    types = scene.agents.types[sel]
    if other is not None:  # the types that may go backwards are left as the network has them
        assert (types == int(other)).any()
    torch.manual_seed(0)
    model = BeTopNet(ModelConfig(**TINY_MODEL)).eval()
    inference = BeTopInference(HeadingPathNet(model, [-1.0] * model.config.num_modes))  # every mode backwards
    raw = BeTopMotionModel(inference, BeTopMotionModelConfig(forecast=BeTopPDMForecastConfig(no_reversing=False, cap_off_route="none"))).predict(
        scene, 40, 0.1
    )
    held = BeTopMotionModel(inference, BeTopMotionModelConfig(forecast=BeTopPDMForecastConfig(cap_off_route="none"))).predict(scene, 40, 0.1)
    present = scene.agents.states[sel, -1, :3]
    forward_only = np.isin(types, FORWARD_ONLY_TYPES)
    # without the hold every agent ends behind where it is now ...
    back = raw.poses[:, 0, -1, :2] - present[:, :2]
    assert (back[:, 0] * np.cos(present[:, 2]) + back[:, 1] * np.sin(present[:, 2]) < -1.0).all()
    # ... with it vehicles and cyclists stay put, pedestrians and other objects keep the network's poses
    np.testing.assert_allclose(
        held.poses[forward_only, 0],
        np.broadcast_to(present[forward_only, None], held.poses[forward_only, 0].shape),
        atol=1e-9,
    )
    np.testing.assert_array_equal(held.poses[~forward_only], raw.poses[~forward_only])


@pytest.mark.parametrize("config, field", [(BeTopPDMForecastConfig, "no_reversing"), (BeTopPDMForecastConfig, "mean_off_route")])
@pytest.mark.parametrize("bad", ["no", "yes", 0, 1, None])
def test_the_forecast_switches_take_only_true_or_false(config, field, bad):
    # (the off-route mean's switches: tests/test_forecast_off_route.py tests what they do)
    with pytest.raises(PlannerConfigError, match=f"'{field}' must be true or false"):
        config(**{field: bad})
