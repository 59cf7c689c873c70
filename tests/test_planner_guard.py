"""Every planner's output is checked, BeTop says when it plans blind, and a bounded fuzz of broken
scenes goes through every planner without an exception or a non-finite plan."""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
import pytest

from betop_planner.common.state import AgentIndex, EgoIndex
from betop_planner.maps.map_model import RoadMap
from betop_planner.planners.baselines import braking_speeds, straight_line_trajectory
from betop_planner.planners.fallback import FallbackGuard, PlanLimits, plan_problem
from betop_planner.planners.interface import PlannerInitialization, PlannerInput
from betop_planner.trajectory import Trajectory
from betop_planner.planners.registry import build_planner
from betop_planner.scenarios import generate

EMPTY_MAP = RoadMap("empty", [], [])


@functools.lru_cache(maxsize=None)
def _log(kind: str = "cut_in"):
    return generate(kind, 10000)


def _scene(kind: str = "cut_in", iteration: int = 10):
    return _log(kind).scene_at(iteration)


def _init(planner, log, road_map=None, route=None):
    planner.initialize(PlannerInitialization(road_map or log.map, log.route_roadblock_ids if route is None else route,
                                             log.mission_goal, log.scenario_id))
    return planner


def _with_ego(scene, **fields):
    ego = scene.ego_history.copy()
    for name, value in fields.items():
        ego[-1, getattr(EgoIndex, name)] = value
    return dataclasses.replace(scene, ego_history=ego)


def _lead_ahead(scene, gap: float = 12.0, velocity: float = np.nan):
    """Agent 0 placed ``gap`` m ahead of ego on its heading, with the given velocity (both axes)."""
    ego = scene.ego_state
    states = scene.agents.states.copy()
    valid = scene.agents.valid.copy()
    heading = ego[EgoIndex.HEADING]
    states[0, :, AgentIndex.X] = ego[EgoIndex.X] + (gap + 3.0) * np.cos(heading)
    states[0, :, AgentIndex.Y] = ego[EgoIndex.Y] + (gap + 3.0) * np.sin(heading)
    states[0, :, AgentIndex.HEADING] = heading
    states[0, :, AgentIndex.VX] = velocity
    states[0, :, AgentIndex.VY] = velocity
    valid[0] = True
    return dataclasses.replace(scene, agents=dataclasses.replace(scene.agents, states=states, valid=valid))


# ------------------------------------------------------------------ item 3: outputs are checked
def test_idm_with_a_non_finite_lead_velocity_plans_finite_behind_it():
    log = _log()
    for velocity in (np.nan, np.inf):
        planner = _init(build_planner("idm"), log)
        plan = planner.compute_planner_trajectory(PlannerInput(10, _lead_ahead(_scene(), velocity=velocity)))
        assert np.isfinite(plan.states).all()
        assert plan_problem(plan) is None
        assert planner.generate_planner_report()["num_fallbacks"] == 0  # read as standing, not braked for


def test_the_guard_refuses_an_impossible_first_step_and_brakes_with_the_reason():
    scene = _with_ego(_scene(), VX=60.0, VY=0.0)
    ego = scene.ego_state
    # the plan stands still after the present: ~600 m/s^2 from 60 m/s in 0.1 s
    standing = Trajectory(np.repeat(ego[None], 81, 0), scene.time_s)
    brake = straight_line_trajectory(ego, braking_speeds(60.0, 4.0, 80), scene.time_s)
    assert "step 1 implies 600 m/s^2 at 60.0 m/s" in plan_problem(standing)
    assert plan_problem(brake) is None
    guard = FallbackGuard()
    out = guard.run(3, lambda: standing, lambda: brake, scene)
    assert out is brake
    report = guard.report()
    assert report["num_fallbacks"] == 1 and report["fallback_kinds"] == {"invalid_plan": 1}
    assert report["fallbacks"][0]["reason"].startswith("invalid_plan: step 1 implies 600")
    nan_plan = Trajectory(np.full((81, EgoIndex.SIZE), np.nan), scene.time_s)
    assert guard.run(4, lambda: nan_plan, lambda: brake, scene) is brake
    slow = straight_line_trajectory(_with_ego(_scene(), VX=2.0, VY=0.0).ego_state, braking_speeds(2.0, 4.0, 80), scene.time_s)
    spinning = slow.states.copy()
    spinning[1:, EgoIndex.HEADING] += np.arange(1, 81) * 1.0  # 10 rad/s while barely moving
    assert "yaw rate" in plan_problem(Trajectory(spinning, scene.time_s))
    with pytest.raises(Exception, match="600 m/s"):
        FallbackGuard(strict=True).run(0, lambda: standing, lambda: brake, scene)


@pytest.mark.parametrize("name", ["idm", "constant_velocity", "pdm_closed"])
def test_a_nan_ego_state_gets_a_finite_fallback_that_holds_the_last_finite_state(name):
    log = _log()
    scene = _with_ego(_scene(), X=np.nan, VX=np.nan)
    planner = _init(build_planner(name), log)
    plan = planner.compute_planner_trajectory(PlannerInput(10, scene))
    assert np.isfinite(plan.states).all()
    held = scene.ego_history[-2]  # the last finite state
    np.testing.assert_allclose(plan.states[:, :3], np.broadcast_to(held[:3], plan.states[:, :3].shape))
    reasons = " ".join(r["reason"] for r in planner.generate_planner_report()["fallbacks"])
    assert "non_finite_fallback" in reasons


# ------------------------------------------------------------------ item 4: BeTop says when it plans blind
@pytest.fixture(scope="module")
def betop():
    pytest.importorskip("torch")
    return build_planner("betop")


def test_betop_with_an_empty_map_brakes_and_records_why(betop):
    log = _log()
    scene = dataclasses.replace(_scene(), map=EMPTY_MAP)
    _init(betop, log, road_map=EMPTY_MAP)
    plan = betop.compute_planner_trajectory(PlannerInput(10, scene))
    report = betop.generate_planner_report()
    assert np.isfinite(plan.states).all() and report["num_fallbacks"] == 1
    assert report["blind_steps"] == {"empty_map": 1}
    assert report["fallbacks"][0]["reason"].startswith("blind: empty_map")


def test_betop_kilometres_off_the_map_brakes_and_records_why(betop):
    log = _log()
    scene = _scene()
    ego = scene.ego_history.copy()
    ego[:, EgoIndex.X] += 5000.0
    _init(betop, log)
    betop.compute_planner_trajectory(PlannerInput(10, dataclasses.replace(scene, ego_history=ego)))
    report = betop.generate_planner_report()
    assert report["blind_steps"] == {"off_map": 1} and "no lane within 100 m" in report["fallbacks"][0]["reason"]


def test_betop_without_a_route_plans_and_counts_it_and_the_nan_agents(betop):
    log = _log()
    scene = dataclasses.replace(_scene(), route_roadblock_ids=())
    states = scene.agents.states.copy()
    states[:2, -1, AgentIndex.VX] = np.nan  # two agents the features must drop
    scene = dataclasses.replace(scene, agents=dataclasses.replace(scene.agents, states=states))
    _init(betop, log, route=())
    plan = betop.compute_planner_trajectory(PlannerInput(10, scene))
    report = betop.generate_planner_report()
    assert np.isfinite(plan.states).all()
    assert report["no_route_steps"] == 1 and report["blind_steps"] == {}
    assert report["max_non_finite_agents"] == 2 and report["non_finite_agent_steps"] == 2


# ------------------------------------------------------------------ item 8: bounded fuzz through every planner
def _mutations(scene, rng):
    ego = scene.ego_state
    agents = scene.agents
    n = agents.num_agents

    def agents_with(states=None, valid=None, sizes=None):
        return dataclasses.replace(scene, agents=dataclasses.replace(
            agents, states=agents.states if states is None else states, valid=agents.valid if valid is None else valid,
            sizes=agents.sizes if sizes is None else sizes))

    def poisoned(value):
        states = agents.states.copy()
        idx = rng.choice(n, size=max(1, n // 2), replace=False)
        field = rng.integers(0, AgentIndex.SIZE, size=len(idx))
        states[idx, -1, field] = value
        return agents_with(states=states)

    on_ego = agents.states.copy()
    if n:
        on_ego[0, :, : AgentIndex.HEADING + 1] = ego[: EgoIndex.HEADING + 1]
    far = scene.ego_history.copy()
    far[:, EgoIndex.X] += rng.uniform(2000.0, 8000.0)
    one_step = dataclasses.replace(
        scene, ego_history=scene.ego_history[-1:],
        agents=dataclasses.replace(agents, states=agents.states[:, -1:], valid=agents.valid[:, -1:]))
    empty_tracks = dataclasses.replace(agents, ids=agents.ids[:0], types=agents.types[:0], sizes=agents.sizes[:0],
                                       states=agents.states[:0], valid=agents.valid[:0])
    return {
        "nan_agents": poisoned(np.nan) if n else scene,
        "inf_agents": poisoned(np.inf if rng.random() < 0.5 else -np.inf) if n else scene,
        "zero_agents": dataclasses.replace(scene, agents=empty_tracks),
        "agent_on_ego": agents_with(states=on_ego),
        "empty_map": dataclasses.replace(scene, map=EMPTY_MAP),
        "off_map_ego": dataclasses.replace(scene, ego_history=far),
        "speed_60": _with_ego(scene, VX=60.0, AX=rng.uniform(-20.0, 20.0)),
        "one_state_history": one_step,
        "nan_ego": _with_ego(scene, **{rng.choice(["X", "Y", "HEADING", "VX", "AX"]): np.nan}),
    }


FUZZ_PLANNERS = ["constant_velocity", "constant_acceleration", "idm", "pdm_closed", "betop", "betop_pdm"]


def test_fuzzed_scenes_through_every_planner_never_raise_and_plan_finite_or_fall_back():
    pytest.importorskip("torch")
    rng = np.random.default_rng(16)
    planners = {name: build_planner(name) for name in FUZZ_PLANNERS}
    cases = 0
    for kind, iteration in (("cut_in", 10), ("unprotected_left_turn", 60)):
        log = _log(kind)
        scenes = _mutations(log.scene_at(iteration), rng)
        # a few random combinations of two defects as well
        names = list(scenes)
        for a, b in (rng.choice(names, size=2, replace=False) for _ in range(3)):
            base = _mutations(log.scene_at(iteration), rng)[a]
            scenes[f"{a}+{b}"] = _mutations(base, rng)[b] if base.ego_history.shape[0] > 1 or b != "one_state_history" else base
        for name, planner in planners.items():
            for label, scene in scenes.items():
                _init(planner, log)
                before = planner.generate_planner_report().get("num_fallbacks", 0)
                plan = planner.compute_planner_trajectory(PlannerInput(iteration, scene))  # must not raise
                report = planner.generate_planner_report()
                assert isinstance(plan, Trajectory), (name, label)
                assert np.isfinite(plan.states).all(), (name, label)
                fell_back = report.get("num_fallbacks", 0) > before or bool(report.get("fallbacks"))
                assert plan_problem(plan, PlanLimits()) is None or fell_back, (name, label)
                cases += 1
    assert cases == 2 * len(FUZZ_PLANNERS) * 12
