"""Renders of what BeTop saw and decided: branches, predictions and topology recorded per step."""

import dataclasses

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from model_fixtures import TINY_PLANNER_MODEL  # noqa: E402

from betop_planner.model import BeTopNet, ModelConfig  # noqa: E402
from betop_planner.planners.baselines import ConstantVelocityPlanner  # noqa: E402
from betop_planner.planners.betop.config import BeTopPlannerConfig, SafetyConfig  # noqa: E402
from betop_planner.planners.betop.planner import BeTopPlanner  # noqa: E402
from betop_planner.planners.betop.step_record import BeTopStep  # noqa: E402
from betop_planner.scenarios import generate  # noqa: E402
from betop_planner.sim.engine import simulate  # noqa: E402
from betop_planner.viz.overlays import OverlayRecorder, overlays_from_step  # noqa: E402
from betop_planner.viz.render import render_history_gif, render_scene  # noqa: E402

TINY = ModelConfig(**TINY_PLANNER_MODEL)


@pytest.fixture(scope="module")
def recorded():
    torch.manual_seed(0)
    log = generate("cut_in", 10000)
    planner = BeTopPlanner(BeTopPlannerConfig(safety=SafetyConfig(imminent_distance=0.0)), model=BeTopNet(TINY).eval())
    recorder = OverlayRecorder(planner, log.agents.num_agents)
    history = simulate(log, recorder, "cls_nr")
    return log, history, recorder


def test_every_step_is_recorded_with_all_branches_and_a_topology_per_scene_agent(recorded):
    log, history, recorder = recorded
    assert history.failure is None
    assert sorted(recorder.overlays) == list(range(len(history.trajectories)))
    ov = recorder.overlays[40]
    assert ov.ego_plans.shape[0] == TINY.num_modes * TINY.num_branches and ov.ego_plans.shape[-1] == 2
    assert np.all(np.diff(ov.ego_plan_scores) <= 0)  # best first
    assert ov.topology_scores.shape == (log.agents.num_agents,)
    assert ((ov.topology_scores >= 0) & (ov.topology_scores <= 1)).all()
    # the drawn best branch is the plan the planner chose (positions of its first second)
    chosen = history.trajectories[40].states[1:11, :2]
    assert np.linalg.norm(ov.ego_plans[0, :10] - chosen, axis=-1).max() < 1.0


def test_overlays_change_the_image_and_the_gif_renders(recorded, tmp_path):
    _, history, recorder = recorded
    scene = history.scene_at(40)
    plain = render_scene(scene, plan=history.trajectories[40])
    drawn = render_scene(scene, plan=history.trajectories[40], extra=recorder.overlays[40])
    assert plain.shape == drawn.shape and (plain != drawn).any()
    path = render_history_gif(history, tmp_path / "run.gif", every=30, overlays=recorder.overlays)
    assert (tmp_path / "run.gif").stat().st_size > 0 and path.endswith("run.gif")


def test_a_braking_step_is_titled_and_an_empty_one_draws_nothing(recorded):
    _, _, recorder = recorded
    step = recorder.planner.last_step
    braked = dataclasses.replace(step, scores=np.full_like(step.scores, np.nan), chosen=-1, fallback="imminent_collision")
    ov = overlays_from_step(braked, 10, title="t=1.0s")
    assert ov.title == "t=1.0s  fallback: imminent_collision" and np.all(ov.ego_plan_scores == 0)
    empty = BeTopStep(
        np.zeros((0, 0, 2)),
        np.zeros(0),
        np.zeros(0),
        np.zeros(0),
        -1,
        np.zeros((0, 0, 0, 2)),
        np.zeros((0, 0)),
        np.zeros(0, dtype=int),
        np.zeros(0),
        "non_finite_output",
    )
    assert overlays_from_step(empty, 10) is None


def test_planners_without_a_step_record_nothing():
    log = generate("cut_in", 10000)
    recorder = OverlayRecorder(ConstantVelocityPlanner(), log.agents.num_agents)
    simulate(log, recorder, "cls_nr")
    assert recorder.overlays == {}
