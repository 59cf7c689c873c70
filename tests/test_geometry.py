import numpy as np
import pytest

from betop_planner.common import geometry as g
from betop_planner.common.kinematics import ego_states_from_poses
from betop_planner.common.state import EgoIndex
from betop_planner.common.vehicle import PACIFICA, center_to_rear_axle, rear_axle_to_center


def test_pacifica_matches_nuplan():
    assert PACIFICA.width == pytest.approx(2.297)
    assert PACIFICA.length == pytest.approx(5.176)
    assert PACIFICA.rear_axle_to_center == pytest.approx(5.176 / 2 - 1.127)


def test_local_global_round_trip():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(4, 7, 2)) * 30
    origin = np.concatenate([rng.normal(size=(4, 2)) * 50, rng.uniform(-np.pi, np.pi, (4, 1))], -1)
    back = g.to_global_points(g.to_local_points(pts, origin), origin)
    np.testing.assert_allclose(back, pts, atol=1e-9)
    poses = np.concatenate([pts, rng.uniform(-np.pi, np.pi, (4, 7, 1))], -1)
    back = g.to_global_poses(g.to_local_poses(poses, origin), origin)
    np.testing.assert_allclose(back[..., :2], poses[..., :2], atol=1e-9)
    np.testing.assert_allclose(g.wrap_angle(back[..., 2] - poses[..., 2]), 0, atol=1e-9)


def test_local_frame_known_answer():
    # a point 1 m ahead of a car facing +y lies at (0, 1) world offset
    local = g.to_local_points(np.array([[3.0, 5.0]]), np.array([3.0, 4.0, np.pi / 2]))
    np.testing.assert_allclose(local, [[1.0, 0.0]], atol=1e-12)


def test_wrap_angle_range():
    a = g.wrap_angle(np.array([np.pi, -np.pi, 3 * np.pi, 7.0, -7.0]))
    assert np.all(a >= -np.pi) and np.all(a < np.pi)
    np.testing.assert_allclose(np.cos(a), np.cos([np.pi, -np.pi, 3 * np.pi, 7.0, -7.0]), atol=1e-12)


def test_box_corners_area_and_order():
    c = g.box_corners(np.array([1.0, 2.0, 0.3]), 4.0, 2.0)
    x, y = c[:, 0], c[:, 1]
    area = 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))
    assert area == pytest.approx(8.0)
    np.testing.assert_allclose(c.mean(0), [1.0, 2.0])


def test_polyline_projection_and_interpolation():
    line = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])
    s, lat, h = g.project_points(line, np.array([[5.0, 1.0], [11.0, 5.0], [9.0, 5.0]]))
    np.testing.assert_allclose(s, [5.0, 15.0, 15.0])
    np.testing.assert_allclose(lat, [1.0, -1.0, 1.0])
    np.testing.assert_allclose(h, [0.0, np.pi / 2, np.pi / 2])
    pose = g.interpolate_polyline(line, np.array([15.0, -3.0, 99.0]))
    np.testing.assert_allclose(pose[:, :2], [[10, 5], [0, 0], [10, 10]])
    assert g.arc_length(line)[-1] == pytest.approx(20.0)


def test_resample_keeps_ends_and_spacing():
    line = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])
    r = g.resample_polyline(line, num_points=21)
    np.testing.assert_allclose(np.linalg.norm(np.diff(r, axis=0), axis=1), 1.0, atol=1e-9)
    r2 = g.resample_polyline(line, spacing=3.0)
    np.testing.assert_allclose(r2[-1], [10, 10])
    with pytest.raises(ValueError):
        g.resample_polyline(line, num_points=1)
    with pytest.raises(ValueError):
        g.arc_length(np.zeros((0, 2)))


def test_offset_polyline_left_positive():
    line = np.array([[0.0, 0.0], [10.0, 0.0]])
    np.testing.assert_allclose(g.offset_polyline(line, 2.0), [[0, 2], [10, 2]])


def test_rear_axle_center_round_trip():
    p = np.array([[1.0, 2.0, 0.7]])
    c = rear_axle_to_center(p)
    assert np.linalg.norm(c[0, :2] - p[0, :2]) == pytest.approx(PACIFICA.rear_axle_to_center)
    np.testing.assert_allclose(center_to_rear_axle(c), p)


def test_ego_states_from_circle():
    t = np.arange(60) * 0.1
    radius, rate = 20.0, 0.5
    poses = np.stack([radius * np.sin(rate * t), radius - radius * np.cos(rate * t), rate * t], -1)
    s = ego_states_from_poses(poses)
    mid = s[10:50]
    np.testing.assert_allclose(mid[:, EgoIndex.VX], radius * rate, rtol=1e-2)
    np.testing.assert_allclose(mid[:, EgoIndex.AY], radius * rate**2, rtol=2e-2)
    np.testing.assert_allclose(mid[:, EgoIndex.STEERING], np.arctan(PACIFICA.wheel_base / radius), rtol=1e-2)
    with pytest.raises(ValueError):
        ego_states_from_poses(np.zeros((1, 3)))
