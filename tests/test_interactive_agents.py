"""The interactive closed loop (``cls_i``): the scenario's own driver moves the actors with the
simulated ego as one of its participants."""

from __future__ import annotations

from typing import Callable

import numpy as np
import pytest

from betop_planner.history import Challenge
from betop_planner.metrics import score_history
from betop_planner.planners.registry import build_planner
from betop_planner.scenarios import generate
from betop_planner.scenarios.catalog import EGO_ID
from betop_planner.scenarios.driver import SteppedDriver, simulate_actors
from betop_planner.scenarios.generator import build_setup
from betop_planner.sim.agents import AgentPolicyError
from betop_planner.sim.engine import simulate
from betop_planner.sim.interactive_agents import ExpertCorridor, InteractiveAgents

STEPS = 170  # history + iterations of a log
SCENE_STEPS = 250  # the whole set-up (the flip scenes run on until both have crossed)
DT = 0.1


def test_challenge_names():
    assert Challenge.parse("cls_i") is Challenge.CLOSED_LOOP_INTERACTIVE
    assert Challenge.parse("closed_loop_interactive_agents") is Challenge.CLOSED_LOOP_INTERACTIVE


@pytest.mark.parametrize("scenario_type, seed", [("zipper_merge", 3), ("unprotected_left_turn", 1)])
def test_the_stepped_driver_is_the_driver(scenario_type, seed):
    """Stepped without an external actor, the driver records exactly what simulate_actors does."""
    setup = build_setup(scenario_type, seed)
    whole = simulate_actors(setup.actors, STEPS, setup.light_status)
    driver = SteppedDriver(setup.actors, STEPS, setup.light_status)
    for _ in range(STEPS - 1):
        driver.advance()
    stepped = driver.result()
    for name in ("poses", "velocities", "speeds", "stations", "offsets", "valid", "yielded"):
        np.testing.assert_array_equal(getattr(stepped, name), getattr(whole, name), err_msg=name)
    with pytest.raises(ValueError, match="cannot go past the last"):
        driver.advance()


@pytest.mark.parametrize("scenario_type, seed", [("unsignalized_intersection", 10000), ("cut_in", 10001), ("pedestrian_crossing", 10000)])
def test_log_replay_meets_exactly_the_logged_actors(scenario_type, seed):
    """The expert's own trajectory, tracked by the LQR (off the log by up to ~1.6 m), stays in the
    corridor: every actor is its log and every metric is the non-reactive challenge's."""
    log = generate(scenario_type, seed)
    nr = simulate(log, build_planner("log_replay"), "cls_nr")
    it = simulate(log, build_planner("log_replay"), "cls_i")
    np.testing.assert_allclose(it.agents.states, nr.agents.states, atol=1e-9, rtol=0)
    np.testing.assert_array_equal(it.agents.valid, nr.agents.valid)
    assert score_history(it) == score_history(nr)
    assert it.report["agents_report"]["sees_simulated_ego_from_iteration"] is None


def test_a_planner_that_deviates_moves_the_actors():
    """IDM drives another speed profile than the expert: from the step it leaves the corridor the
    actors react; before it they are the log. A corridor of zero width reacts from the start."""
    log = generate("unprotected_left_turn", 10001)
    nr = simulate(log, build_planner("idm"), "cls_nr")
    it = simulate(log, build_planner("idm"), "cls_i")
    latched = it.report["agents_report"]["sees_simulated_ego_from_iteration"]
    assert latched is not None and latched > 0
    k = latched  # history.agents runs over iterations; the first reaction shows one step later
    np.testing.assert_array_equal(it.agents.states[:, : k + 1], nr.agents.states[:, : k + 1])
    assert np.abs(it.agents.states[:, k + 1 :] - nr.agents.states[:, k + 1 :]).max() > 1.0
    from betop_planner.sim.engine import Simulator, SimulatorConfig

    tight = Simulator(SimulatorConfig(challenge="cls_i"), agent_policy_factory=lambda: InteractiveAgents(ExpertCorridor(0.0, 0.0, 0.0)))
    assert tight.run(log, build_planner("idm")).report["agents_report"]["sees_simulated_ego_from_iteration"] == 0


def _drive(scenario_type: str, seed: int, speed_at: Callable[[float, float, float], float]):
    """Drive ego from outside along its own path with ``speed_at(station, speed, zone_start)``.

    :return: (result, ego row, key agent row, the key agent's first zone on ego's path)."""
    setup = build_setup(scenario_type, seed)
    driver = SteppedDriver(setup.actors, SCENE_STEPS, setup.light_status)
    e, key = driver.index(EGO_ID), driver.index(setup.key_agent_ids[0])
    spec = setup.actors[e]
    zone = driver._sim.zones[(e, key)][0]
    station, speed = spec.start_station, spec.start_speed
    for _ in range(SCENE_STEPS - 1):
        driver.drive_externally(e, spec.path.pose_at(station), speed)
        driver.advance()
        speed = speed_at(station, speed, zone.start_a - spec.length / 2.0)
        station += speed * DT
    return driver.result(), e, key, setup


def _entries(result, e, key, setup):
    return result.zone_entry_steps(e, key, [a.length for a in setup.actors])


def test_ego_that_commits_is_given_way():
    """In the log ego waits for the crossing agent; an ego that keeps its speed through the
    junction is given way: the agent yields to it and enters the zone after it."""
    assert generate("unsignalized_intersection", 0).metadata["outcome"] == "ego_yielded"
    result, e, key, setup = _drive("unsignalized_intersection", 0, lambda s, v, zone: v)
    ego_in, agent_in = _entries(result, e, key, setup)
    assert ego_in < agent_in < SCENE_STEPS and result.yielded[key, e] > 0


def test_ego_that_hesitates_is_passed():
    """In the log the crossing agent waits for ego; an ego that brakes to a stop before the
    junction and waits is passed: the agent goes first."""
    assert generate("unsignalized_intersection", 2).metadata["outcome"] == "agent_yielded"

    def stop_before(station, speed, zone_front):
        return max(0.0, speed - 3.0 * DT) if station > zone_front - 25.0 else speed

    result, e, key, setup = _drive("unsignalized_intersection", 2, stop_before)
    ego_in, agent_in = _entries(result, e, key, setup)
    assert agent_in < ego_in == SCENE_STEPS


def test_only_synthetic_logs_are_redriven():
    log = generate("cut_in", 10000)
    foreign = log.__class__(**{**{f: getattr(log, f) for f in log.__dataclass_fields__}, "metadata": {}})
    with pytest.raises(AgentPolicyError, match="synthetic scenarios only"):
        InteractiveAgents().initialize(foreign, foreign.ego[foreign.step_index(0)])
    with pytest.raises(AgentPolicyError, match="before initialize"):
        InteractiveAgents().propagate(0, log.ego[0])


def test_the_cli_runs_the_challenge(tmp_path, capsys):
    """``betop simulate challenge=cls_i`` through the runner: rows, summary, the challenge's name."""
    import json

    from betop_planner.app.cli import main

    out = tmp_path / "run"
    assert main(["simulate", "planner=log_replay", "challenge=cls_i", "scenarios=t_junction_left_turn:10000", "workers=1", f"output_dir={out}"]) == 0
    summary = json.loads((out / "metrics_summary.json").read_text())
    assert summary["scenarios"][0]["challenge"] == "closed_loop_interactive_agents"
    row = json.loads(next(p for p in out.glob("*.json") if p.name != "metrics_summary.json").read_text())
    assert row["agents_see_ego_from"] is None  # the expert's trajectory: the actors saw the expert throughout
    # the expert went first at this junction (measured on the log: t_junction_left_turn/10000 above)
    assert row["ego_passed_first"] == 1.0 and summary["ego_passed_first"] == 1.0 and summary["ego_passed_first_scenarios"] == 1
    assert "challenge=closed_loop_interactive_agents" in capsys.readouterr().out


def _expert_states(log, iteration):
    """The log's ego states from iteration 0 to ``iteration`` (what log replay drives, untracked)."""
    return log.ego[log.num_history : log.num_history + iteration + 1].copy()


def test_a_recovery_from_the_experts_own_state_is_the_log():
    """Handed back where the expert is, the driver drives on as the log does (to the mm: ego's
    speed comes back from its pose differences)."""
    from betop_planner.sim.interactive_agents import recovery_log

    log = generate("stop_and_go", 10000)
    rec = recovery_log(log, _expert_states(log, 30), 30)
    k = log.step_index(30)
    assert rec.ego.shape == log.ego.shape and rec.metadata["recovery_from_iteration"] == 30
    np.testing.assert_array_equal(rec.ego[: k + 1], log.ego[: k + 1])  # the past is the run's
    assert np.abs(rec.ego[k:, :2] - log.ego[k:, :2]).max() < 0.01
    np.testing.assert_allclose(rec.agents.states, log.agents.states, atol=1e-9)


def test_a_recovery_from_a_displaced_ego_returns_to_the_lane():
    """Ego 1.2 m left of the expert: the expert's recovery starts there and blends back into the
    lane within a lane change's distance; the future is smooth enough to track."""
    from betop_planner.common.state import EgoIndex
    from betop_planner.planners.fallback import PlanLimits, plan_problem
    from betop_planner.sim.interactive_agents import recovery_log
    from betop_planner.trajectory import Trajectory

    log = generate("stop_and_go", 10000)
    ego = _expert_states(log, 30)
    heading = ego[30, EgoIndex.HEADING]
    ego[30, EgoIndex.X] -= 1.2 * np.sin(heading)
    ego[30, EgoIndex.Y] += 1.2 * np.cos(heading)
    rec = recovery_log(log, ego, 30)
    k = log.step_index(30)
    d = rec.ego[k:, :2] - log.ego[k:, :2]
    lateral = -np.sin(log.ego[k:, 2]) * d[:, 0] + np.cos(log.ego[k:, 2]) * d[:, 1]
    assert lateral[0] == pytest.approx(1.2) and abs(lateral[20]) < 1.0 and np.abs(lateral[50:]).max() < 0.05
    future = Trajectory(rec.ego[k : k + 81], 3.0, 0.1)
    assert plan_problem(future, PlanLimits()) is None  # a label a planner could drive
    with pytest.raises(AgentPolicyError, match="recovery_log needs ego states up to iteration 40"):
        recovery_log(log, ego, 40)
