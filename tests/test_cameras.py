"""Camera math in the contract's convention: round trips and pinned orientation."""

from __future__ import annotations

import numpy as np
import pytest

from intphys.render.cameras import intrinsics, look_at, project, ring_of_cameras, unproject


def test_world_camera_pixel_round_trip():
    rng = np.random.default_rng(0)
    w2c = look_at(np.array([2.0, -1.5, 1.2]), np.array([0.0, 0.2, 0.3]))
    K = intrinsics(45.0, 128, 96)
    pts = rng.uniform(-0.5, 0.5, (200, 3)) + [0.0, 0.2, 0.3]
    uv, depth = project(pts, w2c, K)
    assert (depth > 0).all()
    np.testing.assert_allclose(unproject(uv, depth, w2c, K), pts, atol=1e-9)


def test_point_straight_ahead_lands_on_the_principal_point():
    eye, target = np.array([3.0, 0.0, 1.0]), np.array([0.0, 0.0, 1.0])
    w2c = look_at(eye, target)
    K = intrinsics(60.0, 64, 48)
    uv, depth = project(target[None], w2c, K)
    np.testing.assert_allclose(uv[0], [32.0, 24.0], atol=1e-9)
    assert depth[0] == pytest.approx(3.0)
    # OpenGL convention: the camera looks along its -z axis.
    q = w2c @ np.array([*target, 1.0])
    assert q[2] == pytest.approx(-3.0)


def test_point_above_lands_higher_in_the_image_and_right_is_right():
    w2c = look_at(np.array([3.0, 0.0, 1.0]), np.array([0.0, 0.0, 1.0]))
    K = intrinsics(60.0, 64, 48)
    centre, _ = project(np.array([[0.0, 0.0, 1.0]]), w2c, K)
    above, _ = project(np.array([[0.0, 0.0, 1.5]]), w2c, K)
    assert above[0, 1] < centre[0, 1]  # a lower row number: row 0 is the top
    # Looking along -x with z up, world +y is to the camera's right.
    right, _ = project(np.array([[0.0, 0.5, 1.0]]), w2c, K)
    assert right[0, 0] > centre[0, 0]


def test_look_at_is_a_rigid_transform():
    w2c = look_at(np.array([1.0, 2.0, 3.0]), np.array([0.0, 0.0, 0.0]))
    R = w2c[:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)


def test_ring_of_cameras_all_see_the_target():
    target = np.array([0.0, 0.0, 0.4])
    cams = ring_of_cameras(6, 3.0, (2.0, 2.5), target, azimuth_offset_deg=15.0)
    K = intrinsics(40.0, 64, 64)
    for w2c in cams:
        uv, depth = project(target[None], w2c, K)
        np.testing.assert_allclose(uv[0], [32.0, 32.0], atol=1e-9)
        assert depth[0] > 0


def test_bad_arguments_are_named():
    with pytest.raises(ValueError, match="coincide"):
        look_at(np.zeros(3), np.zeros(3))
    with pytest.raises(ValueError, match="parallel"):
        look_at(np.array([0.0, 0.0, 2.0]), np.zeros(3))
    with pytest.raises(ValueError, match="fov_y_deg"):
        intrinsics(0.0, 10, 10)
    with pytest.raises(ValueError, match=r"points: expected shape \(N, 3\)"):
        project(np.zeros((3, 2)), np.eye(4), intrinsics(45.0, 8, 8))
