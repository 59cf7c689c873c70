"""Every planner's output is checked over its whole horizon, a failed initialize() brakes with its
reason, BeTop says when it plans blind, and a bounded fuzz of broken scenes and initialisations
goes through every planner without an exception or a non-finite plan.

The fuzz runs ``--fuzz-seeds N`` seeds (or ``BETOP_FUZZ_SEEDS=N``; CI's budget, one seed, by default).
"""

from __future__ import annotations

import dataclasses
import functools
import os
from typing import List

import numpy as np
import pytest

from betop_planner.common.state import AgentIndex, EgoIndex  # noqa: E402
from betop_planner.maps.map_model import RoadMap  # noqa: E402
from betop_planner.planners.baselines import braking_speeds, straight_line_trajectory  # noqa: E402
from betop_planner.planners.fallback import REASON_INITIALIZE, FallbackGuard, PlanLimits, plan_problem  # noqa: E402
from betop_planner.planners.interface import PlannerInitialization, PlannerInput  # noqa: E402
from betop_planner.planners.registry import build_planner  # noqa: E402
from betop_planner.scenarios import SCENARIO_TYPES, generate  # noqa: E402
from betop_planner.sim.engine import simulate  # noqa: E402
from betop_planner.trajectory import Trajectory  # noqa: E402

EMPTY_MAP = RoadMap("empty", [], [])
FUZZ_SEEDS_ENV = "BETOP_FUZZ_SEEDS"
DEFAULT_FUZZ_SEEDS = 1  # CI's budget: ~3 s per seed
FIRST_FUZZ_SEED = 16  # the seed the fuzz always ran with, so one seed is today's fuzz


def fuzz_seeds(config) -> List[int]:
    """:param config: pytest's config. :return: the fuzz seeds (``--fuzz-seeds`` wins over the environment)."""
    raw = config.getoption("--fuzz-seeds") or os.environ.get(FUZZ_SEEDS_ENV) or str(DEFAULT_FUZZ_SEEDS)
    if not raw.strip().isdigit() or int(raw) < 1:
        raise pytest.UsageError(f"--fuzz-seeds / {FUZZ_SEEDS_ENV}: expected a positive integer, got {raw!r}")
    return list(range(FIRST_FUZZ_SEED, FIRST_FUZZ_SEED + int(raw)))


def pytest_generate_tests(metafunc):
    if "fuzz_seed" in metafunc.fixturenames:
        metafunc.parametrize("fuzz_seed", fuzz_seeds(metafunc.config))


@functools.lru_cache(maxsize=None)
def _log(kind: str = "cut_in"):
    return generate(kind, 10000)


def _scene(kind: str = "cut_in", iteration: int = 10):
    return _log(kind).scene_at(iteration)


def _init(planner, log, road_map=None, route=None):
    planner.initialize(
        PlannerInitialization(road_map or log.map, log.route_roadblock_ids if route is None else route, log.mission_goal, log.scenario_id)
    )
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


# ------------------------------------------------------------------ the whole horizon is checked
def _cruise(speed: float = 10.0) -> Trajectory:
    scene = _with_ego(_scene(), VX=speed, VY=0.0)
    return straight_line_trajectory(scene.ego_state, np.full(81, speed), scene.time_s)


def _edited(plan: Trajectory, edit) -> Trajectory:
    states = plan.states.copy()
    edit(states)
    return Trajectory(states, plan.start_time_s, plan.dt)


def _guarded(plan: Trajectory):
    """:return: (what the guard passes on, its report) for a step that returns ``plan``."""
    scene = _with_ego(_scene(), VX=float(plan.states[0, EgoIndex.VX]), VY=0.0)
    brake = straight_line_trajectory(scene.ego_state, braking_speeds(float(plan.states[0, EgoIndex.VX]), 4.0, 80), scene.time_s)
    guard = FallbackGuard()
    out = guard.run(7, lambda: plan, lambda: brake, scene)
    return out, brake, guard.report()


def test_a_200_m_jump_between_steps_1_and_2_is_refused_and_braked_for_with_its_step():
    def jump(states):
        states[2:, EgoIndex.X] += 200.0  # the rest of the plan continues from 200 m further on

    plan = _edited(_cruise(), jump)
    assert plan_problem(plan) == "step 2 moves 201.0 m in 0.1 s (limit 6.0 m: 40 m/s + 2 m)"
    out, brake, report = _guarded(plan)
    assert out is brake and report["fallback_kinds"] == {"invalid_plan": 1}
    assert report["fallbacks"][0] == {"iteration": 7, "reason": "invalid_plan: " + plan_problem(plan)}


def test_a_heading_flipped_by_3_rad_at_step_40_is_refused_and_braked_for_with_its_step():
    def flip(states):
        states[40, EgoIndex.HEADING] += 3.0

    plan = _edited(_cruise(), flip)
    assert plan_problem(plan).startswith("step 40 implies a yaw rate of 30.00 rad/s at 10.0 m/s")
    out, brake, report = _guarded(plan)
    assert out is brake and report["fallbacks"][0]["reason"].startswith("invalid_plan: step 40 implies a yaw rate")


def test_a_speed_change_no_car_makes_late_in_the_horizon_is_refused():
    def reverse(states):  # at 30 m/s, backwards from step 51 on, the heading kept
        states[51:, EgoIndex.X] = 2 * states[50, EgoIndex.X] - states[51:, EgoIndex.X]

    plan = _edited(_cruise(30.0), reverse)
    assert plan_problem(plan) == "steps 46-55 imply 120 m/s^2: their mean speed goes from 30.0 to -30.0 m/s within 0.5 s (limit 100 m/s^2)"
    out, brake, report = _guarded(plan)
    assert out is brake and report["fallbacks"][0]["reason"].startswith("invalid_plan: steps 46-55 imply 120 m/s^2")


def test_plans_a_car_can_drive_pass():
    scene = _with_ego(_scene(), VX=12.0, VY=0.0)
    ego = scene.ego_state
    accelerating = straight_line_trajectory(ego, 12.0 + 3.0 * 0.1 * np.arange(81), scene.time_s)
    braking = straight_line_trajectory(ego, braking_speeds(12.0, 8.0, 80), scene.time_s)

    def jitter(states):
        states[1:, EgoIndex.HEADING] += np.random.default_rng(0).normal(0.0, 0.05, 80)

    standing = _edited(Trajectory(np.repeat(_with_ego(_scene(), VX=0.0, VY=0.0).ego_state[None], 81, 0), scene.time_s), jitter)
    # IDM's and PDM's proposals stop dead at a leader's rear: 14 m/s to 0 within one step at 3 s
    dead_stop = straight_line_trajectory(ego, np.where(np.arange(81) < 30, 14.0, 0.0), scene.time_s)
    for plan in (_cruise(), _cruise(0.0), accelerating, braking, standing, _cruise(60.0), dead_stop):
        assert plan_problem(plan) is None
        out, _, report = _guarded(plan)
        assert out is plan and report["num_fallbacks"] == 0


@pytest.mark.parametrize("name, kind", [("idm", "stop_and_go"), ("pdm_closed", "unprotected_left_turn")])
def test_real_plans_drive_whole_scenarios_without_a_refusal(name, kind):
    # (every planner over every scenario type: measured for PlanLimits' bounds, docs/usage.md)
    history = simulate(_log(kind), build_planner(name))
    kinds = history.report["planner_report"]["fallback_kinds"]
    assert history.failure is None and "invalid_plan" not in kinds, kinds


def test_the_logged_expert_plans_of_every_scenario_type_pass():
    log_replay = build_planner("log_replay")
    for kind in SCENARIO_TYPES:
        log = _log(kind)
        log_replay.initialize_with_log(log)
        _init(log_replay, log)
        for iteration in (0, 40, 80, 120, 149):
            plan = log_replay.compute_planner_trajectory(PlannerInput(iteration, log.scene_at(iteration)))
            assert plan_problem(plan) is None, (kind, iteration, plan_problem(plan))


# ------------------------------------------------------------------ a failed initialize() brakes with its reason
@functools.lru_cache(maxsize=None)
def _built(name: str):
    if name.startswith("betop"):
        pytest.importorskip("torch")
    return build_planner(name)


def _broken_log(log, **fields):
    """The log with a route or map its own checks refuse (a nuPlan scenario may still hold one)."""
    broken = dataclasses.replace(log)
    for name, value in fields.items():
        object.__setattr__(broken, name, value)
    return broken


@pytest.mark.parametrize("name", ["idm", "pdm_closed", "betop_pdm"])
@pytest.mark.parametrize(
    "defect, cause",
    [
        ({"route_roadblock_ids": ()}, "empty route"),
        ({"map": EMPTY_MAP}, "no roadblock"),
    ],
)
def test_a_route_or_map_initialize_cannot_use_brakes_every_step_with_the_reason(name, defect, cause):
    planner = _built(name)
    log = _log()
    history = simulate(_broken_log(log, **defect), planner)  # must not stop the planner, nor raise
    report = history.report["planner_report"]
    steps = len(history.trajectories)
    assert history.failure is None and history.report["num_planner_calls"] == steps
    assert report["num_fallbacks"] == steps and report["fallback_kinds"] == {REASON_INITIALIZE: steps}
    assert report["initialize_failure"].startswith("MapError: ") and cause in report["initialize_failure"]
    assert report["fallbacks"] == [{"iteration": 0, "reason": f"{REASON_INITIALIZE}: {report['initialize_failure']}"}]
    assert abs(history.ego[-1, EgoIndex.VX]) < 0.05  # braked to a stop
    # the failure does not outlive its scenario
    _init(planner, log)
    plan = planner.compute_planner_trajectory(PlannerInput(10, _scene()))
    report = planner.generate_planner_report()
    assert plan_problem(plan) is None and report["num_fallbacks"] == 0 and "initialize_failure" not in report


def test_betop_ranking_by_route_progress_brakes_without_a_route_and_says_why(betop):
    from betop_planner.planners.betop.config import BeTopPlannerConfig, SelectionConfig  # noqa: E402
    from betop_planner.planners.betop.planner import BeTopPlanner

    planner = BeTopPlanner(BeTopPlannerConfig(selection=SelectionConfig(scoring="pdm")), inference=betop.inference)
    log = _log()
    _init(planner, log, route=())
    plan = planner.compute_planner_trajectory(PlannerInput(10, dataclasses.replace(_scene(), route_roadblock_ids=())))
    report = planner.generate_planner_report()
    assert np.isfinite(plan.states).all() and plan.states[-1, EgoIndex.VX] == pytest.approx(0.0)
    assert report["fallback_kinds"] == {REASON_INITIALIZE: 1} and "empty route" in report["initialize_failure"]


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
        return dataclasses.replace(
            scene,
            agents=dataclasses.replace(
                agents,
                states=agents.states if states is None else states,
                valid=agents.valid if valid is None else valid,
                sizes=agents.sizes if sizes is None else sizes,
            ),
        )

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
        scene, ego_history=scene.ego_history[-1:], agents=dataclasses.replace(agents, states=agents.states[:, -1:], valid=agents.valid[:, -1:])
    )
    empty_tracks = dataclasses.replace(
        agents, ids=agents.ids[:0], types=agents.types[:0], sizes=agents.sizes[:0], states=agents.states[:0], valid=agents.valid[:0]
    )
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


def test_fuzzed_scenes_through_every_planner_never_raise_and_plan_finite_or_fall_back(fuzz_seed):
    pytest.importorskip("torch")
    rng = np.random.default_rng(fuzz_seed)
    planners = {name: _built(name) for name in FUZZ_PLANNERS}
    cases = expected = 0
    for kind, iteration in (("cut_in", 10), ("unprotected_left_turn", 60)):
        log = _log(kind)
        scenes = _mutations(log.scene_at(iteration), rng)
        # a few random combinations of two defects as well
        names = list(scenes)
        for a, b in (rng.choice(names, size=2, replace=False) for _ in range(3)):
            base = _mutations(log.scene_at(iteration), rng)[a]
            scenes[f"{a}+{b}"] = _mutations(base, rng)[b] if base.ego_history.shape[0] > 1 or b != "one_state_history" else base
        assert len(scenes) >= 10  # the 9 defects and at least one combination (a pair may be drawn twice)
        expected += len(planners) * len(scenes)
        for name, planner in planners.items():
            for label, scene in scenes.items():
                _init(planner, log)
                _check_one_step(planner, iteration, scene, (name, label))
                cases += 1
    assert cases == expected


def _check_one_step(planner, iteration: int, scene, label) -> None:
    """One step must not raise and must plan finite, or fall back (and say so)."""
    before = planner.generate_planner_report().get("num_fallbacks", 0)
    plan = planner.compute_planner_trajectory(PlannerInput(iteration, scene))  # must not raise
    report = planner.generate_planner_report()
    assert isinstance(plan, Trajectory), label
    assert np.isfinite(plan.states).all(), label
    fell_back = report.get("num_fallbacks", 0) > before or bool(report.get("fallbacks"))
    assert plan_problem(plan, PlanLimits()) is None or fell_back, label


def _initializations(log, other_map: RoadMap, rng):
    """Malformed (map, route) pairs a planner may be initialised with."""
    route = tuple(log.route_roadblock_ids)
    return {
        "empty_route": (log.map, ()),
        "unknown_roadblocks": (log.map, ("ghost_a", "ghost_b")),
        "route_with_a_ghost": (log.map, route + ("ghost",)),
        "shuffled_route": (log.map, tuple(rng.permutation(route).tolist())),
        "last_roadblock_only": (log.map, route[-1:]),
        "repeated_route": (log.map, route + route),
        "not_strings": (log.map, (None, 42)),
        "empty_map": (EMPTY_MAP, route),
        "empty_map_and_route": (EMPTY_MAP, ()),
        "another_scenarios_map": (other_map, route),
    }


def test_fuzzed_initializations_through_every_planner_never_raise_and_brake_or_plan(fuzz_seed):
    pytest.importorskip("torch")
    rng = np.random.default_rng(fuzz_seed + 1)
    planners = {name: _built(name) for name in FUZZ_PLANNERS}
    kinds = ("cut_in", "unprotected_left_turn")
    cases = 0
    for kind, other in zip(kinds, reversed(kinds)):
        log = _log(kind)
        iteration = int(rng.integers(0, 150))
        for label, (road_map, route) in _initializations(log, _log(other).map, rng).items():
            # the scene carries the same map and route, as the simulator's does
            scene = dataclasses.replace(log.scene_at(iteration), map=road_map, route_roadblock_ids=route)
            for name, planner in planners.items():
                planner.initialize(PlannerInitialization(road_map, route, log.mission_goal, log.scenario_id))  # must not raise
                _check_one_step(planner, iteration, scene, (name, label))
                cases += 1
    assert cases == 2 * len(FUZZ_PLANNERS) * 10
