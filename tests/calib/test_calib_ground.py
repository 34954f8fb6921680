"""RANSAC road plane: vectorised == plain-loop reference, walls never win, accumulation and jumps."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calib.ground import GroundModel, ransac_plane, ransac_plane_reference

R_TILT = Rotation.from_euler("ZYX", [6.0, 10.0, 4.0], degrees=True).as_matrix()  # R_road_sensor


def _scene(rng, n_ground=1500, n_wall=3000, noise=0.03, R=R_TILT):
    """Road z = -6 and a wall y = -3 (road frame), returned in the sensor frame (p_s = Rᵀ p_r)."""
    g = np.column_stack([rng.uniform(-40, 40, n_ground), rng.uniform(-20, 20, n_ground), np.full(n_ground, -6.0)])
    w = np.column_stack([rng.uniform(-40, 40, n_wall), np.full(n_wall, -3.0), rng.uniform(-6, 6, n_wall)])
    pts = np.vstack([g, w])
    pts += rng.normal(0, noise, pts.shape)
    return pts @ R, R[2]


def test_vectorised_agrees_with_plain_loop_reference():
    rng = np.random.default_rng(0)
    pts, _ = _scene(rng, 400, 600)
    a = ransac_plane(pts, 60, 0.1, 45.0, np.random.default_rng(42))
    b = ransac_plane_reference(pts, 60, 0.1, 45.0, np.random.default_rng(42))
    assert a is not None and b is not None
    np.testing.assert_allclose(a.normal, b.normal, atol=1e-10)  # eigh of the covariance vs SVD: rounding
    assert a.d == pytest.approx(b.d, abs=1e-9)
    assert np.array_equal(a.inliers, b.inliers)


def test_refit_is_the_least_squares_plane_of_the_inliers():
    """Against an answer written a third way: the ordinary least-squares plane z = a x + b y + c through
    noise-free road points, with off-plane points beside them that must not be inliers."""
    rng = np.random.default_rng(7)
    xy = rng.uniform(-30, 30, (500, 2))
    a_true, b_true, c_true = 0.05, -0.12, -6.0
    pts = np.column_stack([xy, a_true * xy[:, 0] + b_true * xy[:, 1] + c_true])
    pts = np.vstack([pts, pts[:40] + [0, 0, 1.5]])  # off-plane points (a kerb, a car roof): not inliers
    coef, *_ = np.linalg.lstsq(np.column_stack([xy, np.ones(len(xy))]), pts[:500, 2], rcond=None)
    n_ls = np.array([-coef[0], -coef[1], 1.0]) / np.linalg.norm([coef[0], coef[1], 1.0])
    for fit in (ransac_plane, ransac_plane_reference):
        plane = fit(pts, 30, 0.05, 45.0, np.random.default_rng(1))
        np.testing.assert_allclose(plane.normal, n_ls, atol=1e-9)
        assert plane.d == pytest.approx(-coef[2] * n_ls[2], abs=1e-9)
        assert plane.inliers[:500].all() and not plane.inliers[500:].any()


def test_dominant_wall_is_never_the_road():
    rng = np.random.default_rng(1)
    pts, up = _scene(rng)  # the wall has twice the ground's points
    plane = ransac_plane(pts, 100, 0.1, 45.0, np.random.default_rng(3))
    assert np.degrees(np.arccos(plane.normal @ up)) < 0.02  # 3 cm noise, 1500 points over 80 m
    assert plane.d == pytest.approx(6.0, abs=0.01)
    assert np.count_nonzero(plane.inliers) >= 0.95 * 1500


def test_nothing_flat_enough_gives_none():
    rng = np.random.default_rng(2)
    pts, _ = _scene(rng, 0, 2000)  # only the wall
    assert ransac_plane(pts, 100, 0.1, 45.0, np.random.default_rng(0)) is None
    # a 30° slope is refused under a 20° tilt limit, accepted under 45°
    R30 = Rotation.from_euler("x", 30, degrees=True).as_matrix()
    slope, _ = _scene(rng, 2000, 0, R=R30)
    assert ransac_plane(slope, 100, 0.1, 20.0, np.random.default_rng(0)) is None
    assert ransac_plane(slope, 100, 0.1, 45.0, np.random.default_rng(0)) is not None


def test_ground_model_accumulates_then_detects_a_jump():
    rng = np.random.default_rng(4)
    gm = GroundModel(80, 0.1, 45.0, 0.3, np.random.default_rng(5))
    for _ in range(3):
        pts, up = _scene(rng, 1500, 300)
        assert gm.fit(pts) is False
    assert np.degrees(np.arccos(gm.normal @ up)) < 0.01
    assert gm.sigma_deg() < 0.01
    R_b = Rotation.from_euler("x", 1.0, degrees=True).as_matrix() @ R_TILT  # the mount tipped by 1°
    jumped = [gm.fit(_scene(rng, 1500, 300, R=R_b)[0]) for _ in range(2)]
    assert jumped == [False, True]  # one odd fit is not a jump, two are
    assert np.degrees(np.arccos(gm.normal @ R_b[2])) < 0.02


def test_a_sensor_whose_ground_begins_beyond_the_ground_range_takes_its_plane_from_the_nearest_ground():
    # a VLP-16 Hi-Res 12 m up: its lowest beam (-10 deg) meets the ground 68 m out, beyond ground_max_range_m
    # (60 m), where only a pole's points lie; level and noiseless, the plane is z = -12 exactly
    from calib.api import Scan
    from calib.frontend import GROUND_MIN_POINTS, Frontend
    from calib.params import Wen2023Params

    height_m, az = 12.0, np.radians(np.arange(0.0, 360.0, 0.2))
    rings = [height_m / np.tan(np.radians(e)) for e in (10.0, 8.67, 7.33)]  # 68, 78, 93 m
    ground = np.vstack([np.column_stack([r * np.cos(az), r * np.sin(az), np.full(az.size, -height_m)]) for r in rings])
    pole = np.column_stack([np.full(73, 3.0), np.full(73, 1.0), np.linspace(-height_m, 0.0, 73)])
    points = np.vstack([pole, ground]).astype(np.float32)
    params = Wen2023Params()
    assert np.count_nonzero(np.linalg.norm(points, axis=1) <= params.ground_max_range_m) < GROUND_MIN_POINTS
    front = Frontend(params)
    for k in range(3):
        front.step(Scan(points=points, time=np.zeros(len(points), np.float32), stamp=0.1 * k), None)
    assert front.ground.normal is not None
    np.testing.assert_allclose(np.abs(front.ground.normal), [0.0, 0.0, 1.0], atol=1e-6)
    assert abs(front.ground.d) == pytest.approx(height_m, abs=1e-5)
