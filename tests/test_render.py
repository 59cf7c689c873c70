"""Bird's-eye renderer: PNG content, overlays, determinism, GIF frame count."""

from __future__ import annotations

import math
import time

import matplotlib.image as mpimg
import numpy as np
import pytest
from matplotlib.colors import to_rgb
from PIL import Image
from test_baselines import ROUTE, agent_tracks, ego_history, make_scene, straight_road_map

from betop_planner.common.state import AgentType, EgoIndex, TrafficLightStatus
from betop_planner.common.vehicle import PACIFICA
from betop_planner.history import Challenge, SimulationHistory
from betop_planner.maps.map_model import Crosswalk, RoadMap
from betop_planner.planners.baselines import ConstantVelocityPlanner
from betop_planner.planners.interface import PlannerInitialization, PlannerInput
from betop_planner.scene import ScenarioLog, TrafficLights
from betop_planner.viz import EGO_COLOR, RenderConfig, RenderError, RenderOverlays, render_history_gif, render_scene
from betop_planner.viz.render import AGENT_COLORS, LIGHT_COLORS

SIZE_PX, RADIUS = 400, 25.0
PX_PER_M = SIZE_PX / (2 * RADIUS)
EGO_X = 80.0  # ego on lane l0, 20 m before the light-controlled connector
CONFIG = RenderConfig(radius=RADIUS, size_px=SIZE_PX)


def _map_with_crosswalk() -> RoadMap:
    base = straight_road_map()
    cw = Crosswalk("cw0", np.array([[80, -2], [84, -2], [84, 5.5], [80, 5.5]]))
    return RoadMap("with_cw", base.lanes.values(), base.roadblocks.values(), crosswalks=[cw])


def _scene(lights=None):
    m = _map_with_crosswalk()
    agents = agent_tracks(
        [
            {"x": 95.0, "y": 0.0, "vx": 5.0, "id": "car"},
            {"x": 90.0, "y": 3.5, "vx": 2.0, "id": "bike", "type": int(AgentType.BICYCLE), "length": 1.8, "width": 0.7},
        ]
    )
    return make_scene(m, ego_history(EGO_X, 0.0, 0.0, 6.0), agents, lights)


def _mask_of(image: np.ndarray, color: str, tol: float = 2.5 / 255) -> np.ndarray:
    """[H, W] pixels equal to a colour (image float RGB(A) in [0, 1])."""
    return np.all(np.abs(image[..., :3] - np.asarray(to_rgb(color))) <= tol, axis=-1)


def _pixel(x: float, y: float, ego_x: float, ego_y: float):
    """World point -> (row, col) on a view centred on ego (y axis up)."""
    return (SIZE_PX / 2 - (y - ego_y) * PX_PER_M, SIZE_PX / 2 + (x - ego_x) * PX_PER_M)


def test_png_is_written_and_shows_ego_where_it_is(tmp_path):
    scene = _scene()
    out = render_scene(scene, path=tmp_path / "sub" / "scene.png", config=CONFIG)
    data = open(out, "rb").read()
    assert len(data) > 1000 and data[:8] == b"\x89PNG\r\n\x1a\n"
    img = mpimg.imread(out)
    assert img.shape[:2] == (SIZE_PX, SIZE_PX)
    ego = _mask_of(img, EGO_COLOR)
    area_m2 = ego.sum() / PX_PER_M**2
    assert 0.5 * PACIFICA.length * PACIFICA.width < area_m2 < 1.5 * PACIFICA.length * PACIFICA.width
    rows, cols = np.nonzero(ego)
    er, ec = _pixel(EGO_X + PACIFICA.rear_axle_to_center, 0.0, EGO_X, 0.0)  # box centre, ahead of the rear axle
    # the heading tick and trail are drawn over / beside the box: allow a couple of pixels
    assert abs(rows.mean() - er) < 2.0 and abs(cols.mean() - ec) < 3.0
    # the car 15 m ahead is drawn in the vehicle colour, at its place
    car = _mask_of(img, AGENT_COLORS[int(AgentType.VEHICLE)])
    r, c = np.nonzero(car)
    cr, cc = _pixel(95.0, 0.0, EGO_X, 0.0)
    assert len(r) > 20 and abs(r.mean() - cr) < 3.0 and abs(c.mean() - cc) < 3.0
    assert _mask_of(img, AGENT_COLORS[int(AgentType.BICYCLE)]).sum() > 5


def test_connectors_take_the_colour_of_their_light():
    red = render_scene(_scene({"c0": TrafficLightStatus.RED}), config=CONFIG).astype(float) / 255
    green = render_scene(_scene({"c0": TrafficLightStatus.GREEN}), config=CONFIG).astype(float) / 255
    red_hex, green_hex = LIGHT_COLORS[int(TrafficLightStatus.RED)], LIGHT_COLORS[int(TrafficLightStatus.GREEN)]
    assert _mask_of(red, red_hex).sum() > 20 and _mask_of(red, green_hex).sum() == 0
    assert _mask_of(green, green_hex).sum() > 20 and _mask_of(green, red_hex).sum() == 0


def test_render_is_deterministic_and_fast():
    scene = _scene({"c0": TrafficLightStatus.RED})
    start = time.perf_counter()
    a = render_scene(scene, config=RenderConfig())  # the default 800 px canvas
    elapsed = time.perf_counter() - start
    b = render_scene(scene, config=RenderConfig())
    np.testing.assert_array_equal(a, b)
    assert a.shape == (800, 800, 4) and a.dtype == np.uint8
    assert elapsed < 2.0  # budget 1 s; slack for a shared CI core


def test_plan_and_overlays_are_drawn_and_checked():
    scene = _scene()
    plain = render_scene(scene, config=CONFIG)
    planner = ConstantVelocityPlanner()
    planner.initialize(PlannerInitialization(scene.map, ROUTE, np.zeros(3)))
    plan = planner.compute_planner_trajectory(PlannerInput(0, scene))
    with_plan = render_scene(scene, plan, config=CONFIG)
    assert np.any(plain != with_plan)
    t = np.linspace(0, 8, 17)
    preds = np.stack(
        [  # [A=2, M=2, T, 2] in ego frame: straight and drifting left
            np.stack([np.stack([20 + 5 * t, 0 * t], -1), np.stack([20 + 5 * t, 0.3 * t], -1)]),
            np.stack([np.stack([10 + 2 * t, 3.5 + 0 * t], -1), np.stack([10 + 2 * t, 3.5 - 0.2 * t], -1)]),
        ]
    )
    branches = np.stack([np.stack([6 * t, k * 0.2 * t], -1) for k in range(-1, 2)])  # [K=3, T, 2]
    overlays = RenderOverlays(
        predictions=preds,
        prediction_probs=np.array([[0.8, 0.2], [0.5, 0.5]]),
        ego_plans=branches,
        ego_plan_scores=np.array([0.1, 0.7, 0.2]),
        topology_scores=np.array([0.9, 0.0]),
        in_ego_frame=True,
        title="overlays",
    )
    with_overlays = render_scene(scene, plan, overlays, config=CONFIG)
    assert np.any(with_overlays != with_plan)
    with pytest.raises(RenderError, match="predictions"):
        render_scene(scene, extra=RenderOverlays(predictions=np.zeros((2, 8, 2))), config=CONFIG)
    # a step where the planner predicted no agent ([0, M, T, 2]) draws the plans alone
    no_agents = RenderOverlays(
        predictions=np.zeros((0, 6, 17, 2)),
        prediction_probs=np.zeros((0, 6)),
        prediction_agent_index=np.zeros(0, dtype=int),
        ego_plans=branches,
        in_ego_frame=True,
    )
    only_plans = RenderOverlays(ego_plans=branches, in_ego_frame=True)
    assert np.array_equal(render_scene(scene, plan, no_agents, config=CONFIG), render_scene(scene, plan, only_plans, config=CONFIG))
    with pytest.raises(RenderError, match="topology_scores"):
        render_scene(scene, extra=RenderOverlays(topology_scores=np.zeros(5)), config=CONFIG)
    with pytest.raises(RenderError, match="ego_plan_scores"):
        render_scene(scene, extra=RenderOverlays(ego_plans=branches, ego_plan_scores=np.zeros(2)), config=CONFIG)


def _history(num_iterations: int) -> SimulationHistory:
    m = straight_road_map()
    total = 20 + 150 + 80
    t = 0.1 * np.arange(total)
    ego = np.zeros((total, EgoIndex.SIZE))
    ego[:, EgoIndex.X] = 5.0 + 6.0 * t
    ego[:, EgoIndex.VX] = 6.0
    agents = agent_tracks([{"x": 40.0, "y": 0.0, "vx": 6.0}], num=total)
    lights = TrafficLights(("c0",), np.where(t < 5.0, int(TrafficLightStatus.RED), int(TrafficLightStatus.GREEN))[:, None])
    log = ScenarioLog("test/0", "test", m, ROUTE, np.array([290.0, 0, 0]), ego, agents, lights)
    planner = ConstantVelocityPlanner()
    planner.initialize(PlannerInitialization(m, ROUTE, log.mission_goal, log.scenario_id))
    plans = [planner.compute_planner_trajectory(PlannerInput(i, log.scene_at(i))) for i in range(num_iterations - 1)]
    k = log.num_history
    return SimulationHistory(
        log,
        Challenge.OPEN_LOOP,
        ego[k : k + num_iterations],
        agents.slice_time(k, k + num_iterations),
        plans,
        "constant_velocity",
        np.zeros(num_iterations - 1),
    )


@pytest.mark.parametrize("every", [1, 3])
def test_gif_has_one_frame_per_every_iterations(tmp_path, every):
    history = _history(10)
    out = render_history_gif(history, tmp_path / "run.gif", every=every, config=RenderConfig(radius=30.0, size_px=160))
    with Image.open(out) as gif:
        assert gif.format == "GIF"
        assert gif.n_frames == math.ceil(10 / every)
        assert gif.info["duration"] == every * 100
    with pytest.raises(RenderError, match="every"):
        render_history_gif(history, tmp_path / "bad.gif", every=0)
