"""PDM-Closed follows tuplan_garage's PDM-Closed rule by rule (benchmarks/tuplan_pdm_crosscheck.py
compares the two inside nuPlan's simulator); each test perturbs one rule and sees its output move."""

from __future__ import annotations

import numpy as np
from metrics_fixtures import LANE_WIDTH, _lane, ego_from_xy, straight_map
from scipy.signal import savgol_filter
from shapely.geometry import box

from betop_planner.common.idm import idm_acceleration
from betop_planner.common.lqr import VELOCITY_FIT_NUPLAN, VELOCITY_FIT_TUPLAN, fit_velocity_profile
from betop_planner.common.state import EgoIndex, TrafficLightStatus
from betop_planner.common.vehicle import PACIFICA
from betop_planner.maps.map_model import Lane, Roadblock, RoadMap
from betop_planner.metrics.pdm_scorer import COMFORT_WINDOWS_NUPLAN, COMFORT_WINDOWS_TUPLAN, batched_comfort, ego_areas
from betop_planner.planners.pdm.motion_models import AgentForecast
from betop_planner.planners.pdm.observation import PDMObservation
from betop_planner.planners.pdm.proposals import (
    PDM_ACCELERATION_EXPONENT,
    ProposalConfig,
    RedLights,
    build_proposal_paths,
    generate_proposals,
)

DT = 0.1
ROUTE = ("rb0", "rb1", "rb2")


def ego_state(x: float, speed: float, y: float = 0.0) -> np.ndarray:
    """:return: [EgoIndex.SIZE] an eastbound ego at constant speed."""
    state = ego_from_xy(np.array([[x, y], [x + 1.0, y]]))[0]
    state[EgoIndex.VX] = speed
    return state


def static_box(x: float, y: float, steps: int) -> PDMObservation:
    """:return: one parked 4.5 x 2 m car, as PDM's observation."""
    poses = np.tile([x, y, 0.0], (1, steps + 1, 1))
    fc = AgentForecast(np.array(["car"], dtype=object), [0], np.array([[4.5, 2.0]]), poses, np.ones((1, steps + 1), bool), DT)
    return PDMObservation.from_forecast(fc, ego_state(0.0, 0.0))


def unroll(road: RoadMap, ego: np.ndarray, observation: PDMObservation, red: RedLights = RedLights.none(), steps: int = 20):
    paths = build_proposal_paths(road, ROUTE, ego[:3], ProposalConfig())
    return generate_proposals(paths, ego, observation, red, steps, DT, ProposalConfig())


def test_first_step_brakes_against_the_zero_leader_then_the_search_takes_over():
    # tuplan_garage searches the leader at every second step only; before the first search its
    # leader is all zeros, so every moving proposal brakes at decel_max for one step
    road, cfg = straight_map(), ProposalConfig()
    empty = static_box(1000.0, 50.0, 20)
    prop = unroll(road, ego_state(10.0, 8.0), empty)
    np.testing.assert_allclose(prop.speeds[:, 1], 8.0 - cfg.decel_max * DT)
    # from step 2 on the free road accelerates the fast policies again
    assert (prop.speeds[prop.target_speed > 9.0, 2] > prop.speeds[prop.target_speed > 9.0, 1]).all()
    standing = unroll(road, ego_state(10.0, 0.0), empty)
    np.testing.assert_allclose(standing.speeds[:, 1], 0.0)  # the zero leader holds a standing ego


def test_free_road_uses_exponent_ten_and_the_path_end_half_a_length_behind():
    road, cfg = straight_map(), ProposalConfig()
    prop = unroll(road, ego_state(10.0, 8.0), static_box(1000.0, 50.0, 20))
    v, s = prop.speeds[:, 2], prop.stations[:, 2]
    gap = 300.0 - s - 0.5 * PACIFICA.length  # the straight route is 300 m long
    args = (v, gap, 0.0, prop.target_speed, cfg.min_gap_to_lead_agent, cfg.headway_time, cfg.accel_max, cfg.decel_max)
    got = (prop.speeds[:, 3] - v) / DT
    np.testing.assert_allclose(got, idm_acceleration(*args, exponent=PDM_ACCELERATION_EXPONENT), atol=1e-9)
    assert np.abs(got - idm_acceleration(*args, exponent=4.0)).max() > 0.1


def test_leader_gap_is_the_distance_between_the_boxes():
    # a parked car 0.8 m to the left of the centreline, inside the centre path's corridor: its gap
    # is the box distance, so a car beside the path brakes the proposals as one dead ahead would
    road = straight_map()
    ego = ego_state(10.0, 8.0)
    ahead = unroll(road, ego, static_box(40.0, 0.0, 20))
    beside = unroll(road, ego, static_box(40.0, 0.8, 20))
    centre = ahead.lateral_index == 0
    np.testing.assert_allclose(ahead.speeds[centre], beside.speeds[centre], atol=1e-9)
    assert ahead.lead_kind[int(np.nonzero(centre)[0][0])] == "agent"
    free = unroll(road, ego, static_box(1000.0, 50.0, 20))
    assert free.speeds[centre, -1][-1] > ahead.speeds[centre, -1][-1] + 0.5  # the fastest policy brakes for it


def test_offset_paths_shift_each_point_along_its_own_heading():
    # a lane with a kink: tuplan_garage shifts each point along the normal of its own heading
    # (the direction to the next point), not the corner's bisector
    pts = np.array([[0.0, 0.0], [50.0, 0.0], [100.0, 20.0], [150.0, 20.0]])
    lane = Lane("k", "rbk", pts, pts + [0.0, 2.0], pts - [0.0, 2.0], speed_limit=15.0)
    road = RoadMap("kink", [lane], [Roadblock("rbk", ("k",))])
    paths = build_proposal_paths(road, ("rbk",), np.array([1.0, 0.0, 0.0]), ProposalConfig())
    heading = np.arctan2(20.0, 50.0)  # the point at the kink's start looks to the next point
    assert paths.offsets[0] == 0.0  # the centreline first: equal scores pick its proposals, as tuplan_garage's
    np.testing.assert_allclose(paths.polylines[2, 1], pts[1] + np.array([-np.sin(heading), np.cos(heading)]))
    np.testing.assert_allclose(paths.headings[2, 1], heading)


def test_a_red_connector_is_a_standing_leader_unless_ego_is_inside_it():
    road = straight_map()
    red_polygon = road.lane("a1").polygon  # treat the next lane as a red connector's polygon
    red = RedLights(("red_light_a1",), np.array([red_polygon], dtype=object))
    ego = ego_state(60.0, 8.0)
    free = unroll(road, ego, static_box(1000.0, 50.0, 40), steps=40)
    stopped = unroll(road, ego, static_box(1000.0, 50.0, 40), red, steps=40)
    centre = stopped.lateral_index == 0
    assert stopped.lead_kind[int(np.nonzero(centre)[0][0])] == "red_light"
    front = stopped.stations[centre] + PACIFICA.front_length
    assert (front[:, -1] < 100.0 + 0.5).all() and (free.stations[centre, -1] + PACIFICA.front_length > 100.5).any()
    assert red.containing(ego_state(150.0, 0.0)) == ("red_light_a1",)
    assert red.containing(ego) == ()
    lights = RedLights.of_route(road, ["a0", "a1"], {"a1": TrafficLightStatus.RED, "a0": TrafficLightStatus.GREEN})
    assert lights.ids == ("red_light_a1",)
    assert RedLights.of_route(road, ["a1"], {"a1": TrafficLightStatus.RED}, ignored=("red_light_a1",)).ids == ()


def test_tuplan_velocity_fit_is_the_minimiser_of_its_regulariser():
    # tuplan_garage's BatchLQRTracker builds its difference matrix with the +1 entries overwritten
    # (all but the last row's): the dense least squares over (v0, accelerations) with that matrix
    # is what the banded fit must give, and it differs from nuPlan's jerk fit on a braking reference
    n, dt, penalty = 41, 0.1, 1e-4
    v = np.maximum(6.9 - 3.0 * dt * np.arange(n), 2.7)
    x = np.concatenate([[0.0], np.cumsum(v[:-1] * dt)])
    poses = np.stack([x, np.zeros(n), np.zeros(n)], -1)[None]
    m = n - 1
    a_mat = np.zeros((m, m))  # displacement k = dt v0 + dt^2 sum_{j<k} a_j (along the heading)
    a_mat[:, 0] = dt
    for k in range(1, m):
        a_mat[k, 1 : k + 1] = dt * dt
    diff = np.zeros((m - 2, m - 1))
    diff[:, :-1] = -np.eye(m - 2)
    diff[-1, -1] = 1.0
    reg = np.hstack([np.zeros((m - 2, 1)), diff])
    sol = np.linalg.solve(a_mat.T @ a_mat + penalty * reg.T @ reg, a_mat.T @ np.diff(x))
    want = sol[0] + np.concatenate([[0.0], np.cumsum(sol[1:] * dt)])
    got = fit_velocity_profile(poses, dt, penalty, VELOCITY_FIT_TUPLAN)[0]
    np.testing.assert_allclose(got, want, atol=1e-8)
    assert abs(fit_velocity_profile(poses, dt, penalty, VELOCITY_FIT_NUPLAN)[0, 0] - got[0]) > 0.05


def test_held_observation_repeats_the_even_steps():
    poses = np.stack([np.arange(7.0), np.zeros(7), np.zeros(7)], -1)[None]  # a car moving 1 m per step
    fc = AgentForecast(np.array(["c"], dtype=object), [0], np.array([[4.5, 2.0]]), poses, np.ones((1, 7), bool), DT)
    obs = PDMObservation.from_forecast(fc, ego_state(-50.0, 0.0))
    held = obs.held(2)
    np.testing.assert_array_equal(held.poses[0, :, 0], [0.0, 0.0, 2.0, 2.0, 4.0, 4.0, 6.0])
    assert obs.held(1) is obs


def test_drivable_lanes_rule_leaves_out_the_surface_beside_the_lanes():
    # a roadblock whose outline is 2 m wider than its lane (a shoulder on the drivable surface)
    half = LANE_WIDTH / 2
    road = RoadMap("shoulder", [_lane("a", "rba", 0.0, 100.0, 0.0, 15.0)], [Roadblock("rba", ("a",), polygon=box(0.0, -half - 2.0, 100.0, half))])
    centers = np.array([[[50.0, 0.0]], [[50.0, -half - 0.6]]])  # in the lane; on the shoulder
    corners = centers[..., None, :] + np.array([[0.5, 0.5], [-0.5, 0.5], [-0.5, -0.5], [0.5, -0.5]])
    surface = ego_areas(road, ["a"], np.array([True]), corners, centers, centers)[1]
    lanes = ego_areas(road, ["a"], np.array([True]), corners, centers, centers, lanes_only=True)[1]
    np.testing.assert_array_equal(surface[:, 0], [False, False])
    np.testing.assert_array_equal(lanes[:, 0], [False, True])


def test_tuplan_comfort_windows_smooth_the_accelerations_over_the_horizon():
    # one 0.6 s braking pulse of -5 m/s^2: nuPlan's 8-step window keeps it below -4.05, the
    # whole-horizon window of tuplan_garage's scorer averages it away
    t = 41
    states = np.zeros((1, t, EgoIndex.SIZE))
    states[0, :, EgoIndex.VX] = 5.0
    states[0, 18:24, EgoIndex.AX] = -5.0
    assert savgol_filter(states[0, :, EgoIndex.AX], t, 2).min() > -4.05
    assert not batched_comfort(states, DT, windows=COMFORT_WINDOWS_NUPLAN)[0]
    assert batched_comfort(states, DT, windows=COMFORT_WINDOWS_TUPLAN)[0]


def test_route_ends_before_a_connector_overlapping_an_earlier_one():
    # two merge connectors overlapping 25 m^2 (as the synthetic zipper merge's do): tuplan_garage
    # takes them for a loop and ends the route before the second; apart, the route stays whole
    from betop_planner.planners.pdm.pdm_closed import cut_route_loops

    def road(second_x: float) -> RoadMap:
        lanes = [
            _lane("l0", "r0", 0.0, 50.0, 0.0, 15.0),
            _lane("c1", "c1", 50.0, 60.0, 0.0, 15.0),
            _lane("c2", "c2", second_x, second_x + 10.0, 0.0, 15.0),
        ]
        blocks = [
            Roadblock("r0", ("l0",)),
            Roadblock("c1", ("c1",), is_connector=True, polygon=box(50.0, -2.5, 60.0, 2.5)),
            Roadblock("c2", ("c2",), is_connector=True, polygon=box(second_x, -2.5, second_x + 10.0, 2.5)),
        ]
        return RoadMap("merge", lanes, blocks)

    assert cut_route_loops(road(55.0), ("r0", "c1", "c2")) == ("r0", "c1")
    assert cut_route_loops(road(60.0), ("r0", "c1", "c2", "c1")) == ("r0", "c1", "c2")
