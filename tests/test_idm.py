import numpy as np

from betop_planner.common.idm import idm_acceleration, idm_step


def test_free_road_accelerates_and_saturates_at_target():
    a = idm_acceleration(np.array([0.0, 10.0, 12.0]), np.inf, 0.0, 10.0)
    assert a[0] == 1.0  # clipped at accel_max
    assert abs(a[1]) < 1e-9
    assert a[2] < 0


def test_close_leader_brakes_at_most_decel_max():
    a = idm_acceleration(10.0, 2.0, 0.0, 15.0)
    assert a == -2.0


def test_batched_broadcast_matches_scalar():
    v = np.array([3.0, 8.0, 12.0])
    gaps = np.array([30.0, np.inf, 10.0])
    lead = np.array([2.0, 0.0, 12.0])
    batched = idm_acceleration(v, gaps, lead, 14.0)
    single = [idm_acceleration(v[i], gaps[i], lead[i], 14.0) for i in range(3)]
    np.testing.assert_allclose(batched, single)


def test_follower_converges_behind_stopped_leader_without_collision():
    s, v, lead = 0.0, 10.0, 60.0
    for _ in range(400):
        a = idm_acceleration(v, lead - s, 0.0, 15.0)
        s, v = idm_step(s, v, a, 0.1)
    assert v < 0.05 and s < lead
