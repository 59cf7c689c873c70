"""The reactive agents' rules that make them nuPlan's IDM agents step for step (docs/crosscheck.md,
"CLS-R"): rails, successor curvature, update order, open-loop timing and target speed timing."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import sim_fixtures as sf

from betop_planner.common.idm import idm_acceleration
from betop_planner.common.state import AgentIndex, AgentType
from betop_planner.maps.map_model import Lane, Roadblock, RoadMap
from betop_planner.sim.agents import AgentPolicyError
from betop_planner.sim.idm_agents import NUPLAN_OPEN_LOOP_TYPES, OPEN_LOOP_TYPES, IDMAgents, IDMAgentsConfig
from betop_planner.sim.lane_rails import baseline_curvature_at_start, baseline_poses, path_to_go, rail_from_poses, rail_piece

H = sf.H


def _speeds_after(log, steps: int = 1, config: IDMAgentsConfig = IDMAgentsConfig()) -> np.ndarray:
    """:return: [N] every agent's speed after ``steps`` reactive steps, ego as logged."""
    policy = IDMAgents(config)
    states, _ = policy.initialize(log, log.ego[H])
    for i in range(steps):
        states, _ = policy.propagate(i, log.ego[H + i])
    return np.hypot(states[:, AgentIndex.VX], states[:, AgentIndex.VY])


# ------------------------------------------------------------------ rails


def test_rail_interpolates_point_headings_and_drops_the_last_point_as_nuplan_paths_do() -> None:
    pts = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 1.0], [3.0, 1.0], [3.0, 1.0]])
    rail = rail_from_poses(baseline_poses(pts))
    # the repeated point collapses and the last one is dropped (nuPlan's create_path_from_se2)
    np.testing.assert_allclose(rail.xy, pts[:3])
    # headings: each point's towards the next, interpolated in arc length (not the segment's)
    pose = rail.at(np.array([0.5, 1.0 + np.sqrt(2.0) / 2.0]))
    np.testing.assert_allclose(pose[:, 2], [np.pi / 8, np.pi / 8], atol=1e-12)
    np.testing.assert_allclose(pose[0, :2], [0.5, 0.0], atol=1e-12)
    assert rail.end == pytest.approx(1.0 + np.sqrt(2.0))


def test_rail_pieces_follow_nuplans_trims_at_the_ends() -> None:
    rail = rail_from_poses(baseline_poses(np.stack([np.arange(6.0), np.zeros(6)], -1)))  # points 0..4 kept
    np.testing.assert_allclose(path_to_go(rail, 1.5)[:, 0], [1.5, 2.0, 3.0, 4.0])
    np.testing.assert_allclose(path_to_go(rail, rail.end)[:, 0], [3.0, 4.0])  # nothing beyond: the last two points
    np.testing.assert_allclose(rail_piece(rail, 0.5, 2.5)[:, 0], [0.5, 1.0, 2.0, 2.5])
    np.testing.assert_allclose(rail_piece(rail, 1.2, 1.7)[:, 0], [1.2, 1.7])


def test_successor_curvature_is_nuplans_three_point_estimate_at_0_2_and_4_m() -> None:
    radius = 20.0
    arc = np.linspace(0.0, 0.5, 200)
    circle = radius * np.stack([np.sin(arc), 1.0 - np.cos(arc)], -1)  # left turn from the origin
    assert baseline_curvature_at_start(circle) == pytest.approx(1.0 / radius, rel=1e-3)
    assert baseline_curvature_at_start(circle * [1.0, -1.0]) == pytest.approx(-1.0 / radius, rel=1e-3)
    # straight for its first 3 m (three points 1 m apart), then a bend: the first points alone see none
    bend = np.concatenate([np.stack([np.arange(4.0), np.zeros(4)], -1), circle[1:] + [3.0, 0.0]])
    assert abs(baseline_curvature_at_start(bend)) > 1e-3


# ------------------------------------------------------------------ update order and timing


def test_agents_move_one_after_another_and_see_the_moved_footprints_before_them() -> None:
    lead, follower = sf.AgentSpec("lead", 30.0, 0.0, 8.0), sf.AgentSpec("follower", 5.0, 0.0, 8.0)
    ahead_first = _speeds_after(sf.make_log(ego_x=-60.0, agents=[lead, follower]))
    behind_first = _speeds_after(sf.make_log(ego_x=-60.0, agents=[follower, lead]))
    assert ahead_first[0] == pytest.approx(behind_first[1])  # the lead's move does not depend on the follower
    assert ahead_first[1] != pytest.approx(behind_first[0], abs=1e-6)
    # lead first: the follower's gap runs from its (snapped) box to the lead's new footprint, whose
    # rear moved 0.8 m, and the lead's new speed is the leader's speed
    v_lead = ahead_first[0]
    gap = (30.0 + 0.8 - 2.25) - (5.0 + 2.25)
    expected = 8.0 + 0.1 * float(idm_acceleration(8.0, gap, v_lead, 15.0))
    assert ahead_first[1] == pytest.approx(expected, abs=1e-9)


def test_open_loop_objects_block_from_the_next_iteration() -> None:
    car = sf.AgentSpec("car", 20.0, 0.0, 8.0)

    def ped(first: int) -> sf.AgentSpec:
        return sf.AgentSpec("ped", 32.0, 0.0, 0.0, type=int(AgentType.PEDESTRIAN), size=(0.5, 0.5), first_iteration=first)

    free = _speeds_after(sf.make_log(ego_x=-40.0, agents=[car]))[0]
    at_1 = _speeds_after(sf.make_log(ego_x=-40.0, agents=[car, ped(1)]))[0]
    at_2 = _speeds_after(sf.make_log(ego_x=-40.0, agents=[car, ped(2)]))[0]
    assert at_1 < free - 0.05, "the pedestrian of iteration 1 holds up the step 0 -> 1 (nuPlan reads the next iteration)"
    assert at_2 == pytest.approx(free)


def _three_lane_map(middle_length: float) -> RoadMap:
    """A straight road of three lanes linked lane -> lane: 0 -> 40 m at 5 m/s, then ``middle_length``
    m at 20 m/s, then 300 m at 20 m/s (points 1 m apart)."""
    spans = [(0.0, 40.0, 5.0), (40.0, 40.0 + middle_length, 20.0), (40.0 + middle_length, 340.0 + middle_length, 20.0)]
    lanes, roadblocks = [], []
    for n, (x0, x1, limit) in enumerate(spans):
        xs = np.linspace(x0, x1, int(round(x1 - x0)) + 1)

        def line(dy: float) -> np.ndarray:
            return np.stack([xs, np.full_like(xs, dy)], -1)

        links = {"predecessors": (f"l{n - 1}",) if n else (), "successors": (f"l{n + 1}",) if n < 2 else ()}
        lanes.append(Lane(f"l{n}", f"rb{n}", line(0.0), line(1.75), line(-1.75), speed_limit=limit, **links))
        rb_links = {"predecessors": (f"rb{n - 1}",) if n else (), "successors": (f"rb{n + 1}",) if n < 2 else ()}
        roadblocks.append(Roadblock(f"rb{n}", (f"l{n}",), **rb_links))
    return RoadMap(f"three_lanes_{middle_length:g}", lanes, roadblocks)


def test_path_extension_tests_the_target_speed_the_agent_last_moved_with() -> None:
    # at 5 m/s the agent keeps 20 + 5 * 1.5 m ahead: the 25 m middle lane is enough, so its path
    # ends there for one step (nuPlan reads the middle lane's 20 m/s only when the agent moves) and
    # that near end brakes it; had the 20 m/s counted at once, the path would reach the long last lane
    speeds = []
    for middle in (25.0, 400.0):
        log = sf.make_log(ego_x=-60.0, agents=[sf.AgentSpec("car", 22.0, 0.0, 5.0)])
        log = dataclasses.replace(log, map=_three_lane_map(middle), route_roadblock_ids=("rb0", "rb1", "rb2"))
        speeds.append(_speeds_after(log)[0])
    assert speeds[0] < speeds[1] - 5e-3


# ------------------------------------------------------------------ bicycles


def test_bicycles_replay_by_default_and_vanish_with_nuplans_open_loop_list() -> None:
    bike = sf.AgentSpec("bike", 10.0, -2.5, 5.0, type=int(AgentType.BICYCLE), size=(1.8, 0.7))
    log = sf.make_log(agents=[bike])
    for config, seen in ((IDMAgentsConfig(), True), (IDMAgentsConfig(open_loop_types=NUPLAN_OPEN_LOOP_TYPES), False)):
        policy = IDMAgents(config)
        _, valid = policy.initialize(log, log.ego[H])
        _, valid_next = policy.propagate(0, log.ego[H])
        assert bool(valid[0]) is seen and bool(valid_next[0]) is seen
    assert set(OPEN_LOOP_TYPES) - set(NUPLAN_OPEN_LOOP_TYPES) == {int(AgentType.BICYCLE)}


def test_config_from_text() -> None:
    assert IDMAgentsConfig.from_text(None) == IDMAgentsConfig()
    cfg = IDMAgentsConfig.from_text("open_loop_types=nuplan, radius=50, max_route_len=3")
    assert cfg.open_loop_types == NUPLAN_OPEN_LOOP_TYPES and cfg.radius == 50.0 and cfg.max_route_len == 3
    assert IDMAgentsConfig.from_text("open_loop_types=1+3").open_loop_types == (1, 3)
    with pytest.raises(AgentPolicyError, match="unknown IDMAgentsConfig field 'radious'"):
        IDMAgentsConfig.from_text("radious=50")


def test_same_inputs_same_agents() -> None:
    log = sf.make_log()
    a, b = _speeds_after(log, steps=20), _speeds_after(log, steps=20)
    np.testing.assert_array_equal(a, b)


def test_a_two_point_baseline_keeps_both_points() -> None:
    rail = rail_from_poses(baseline_poses(np.array([[0.0, 0.0], [2.0, 0.0]])))
    np.testing.assert_allclose(rail.xy, [[0.0, 0.0], [2.0, 0.0]])
    assert rail.end == pytest.approx(2.0)


def test_stepwise_comparison_finds_the_first_parting_step_and_agent() -> None:
    from benchmark_modules import load_benchmark

    stepwise = load_benchmark("nuplan_idm_stepwise")
    states = np.zeros((4, 3, 4))
    states[..., 2] = np.pi  # headings +pi here, -pi there: the same
    valid = np.ones((4, 3), dtype=bool)
    ours = stepwise.AgentSequence(states, valid)
    theirs_states = states.copy()
    theirs_states[..., 2] = -np.pi
    assert stepwise.first_parting(ours, stepwise.AgentSequence(theirs_states, valid)).iteration is None
    theirs_states[2:, 1, 3] = 0.5  # agent 1's speed from iteration 2
    theirs_valid = valid.copy()
    theirs_valid[3, 0] = False  # and agent 0 gone at iteration 3
    p = stepwise.first_parting(ours, stepwise.AgentSequence(theirs_states, theirs_valid))
    assert (p.iteration, p.row, p.what, p.max_state_diff) == (2, 1, "state", 0.5)
    theirs_valid[1, 2] = False
    p = stepwise.first_parting(ours, stepwise.AgentSequence(theirs_states, theirs_valid))
    assert (p.iteration, p.row, p.what) == (1, 2, "presence") and np.isnan(p.theirs).all()
