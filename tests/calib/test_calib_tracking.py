"""Kalman tracks: gating, assignment, birth/death, RTS smoothing, near-side line inliers."""

from __future__ import annotations

import numpy as np
from filterpy.kalman import KalmanFilter

from calib.detection import Detections
from calib.params import Wen2023Params
from calib.tracking import Tracker, cv_F, cv_Q, gate_all, near_side_inliers


def _dets(points, t_rel):
    p = np.asarray(points, float).reshape(-1, 3)
    m = p.shape[0]
    return Detections(p, np.full(m, t_rel), p, None, np.full(m, 50, np.int64), np.zeros(m, bool))


def test_two_vehicles_tracked_through_misses_then_smoothed():
    rng = np.random.default_rng(0)
    p = Wen2023Params()
    tr = Tracker(p)
    truth = lambda t, y, v: np.array([-40.0 + v * t, y, -6.0])
    finished = []
    for k in range(40):
        t = 0.1 * k
        t_rel = 0.03 if k % 2 else 0.07  # each vehicle seen at its own instant of the sweep
        pts = []
        for y, v in ((6.6, 27.0), (10.1, 24.0)):
            if k in (12, 13) and y > 8:
                continue  # two missed frames
            pts.append(truth(t + t_rel, y, v) + rng.normal(0, 0.05, 3))
        finished += tr.step(_dets(pts, t_rel), t)
    assert len(tr.tracks) == 2 and not finished
    ids = {trk.id for trk in tr.tracks}
    for k in range(40, 40 + p.max_misses + 1):  # they leave the view
        finished += tr.step(Detections.empty(), 0.1 * k)
    assert len(finished) == 2 and {f.track_id for f in finished} == ids and not tr.tracks
    for f in finished:
        y = f.positions[0, 1]
        v = 27.0 if y < 8 else 24.0
        true = np.array([truth(t, 6.6 if v == 27.0 else 10.1, v) for t in f.times])
        raw_rms = 0.05 * np.sqrt(3)
        assert np.sqrt(np.mean(np.sum((f.positions - true) ** 2, axis=1))) < 0.6 * raw_rms  # smoothing helps
        assert abs(np.median(f.velocities[:, 0]) - v) < 0.3


def test_gate_all_matches_filterpy_prediction():
    p = Wen2023Params()
    kf = KalmanFilter(dim_x=6, dim_z=3)
    kf.x = np.array([1.0, 2.0, -6.0, 25.0, 0.5, 0.0])
    kf.P = np.diag([0.02, 0.03, 0.01, 4.0, 1.0, 0.5])
    kf.P[0, 3] = kf.P[3, 0] = 0.1
    kf.H = np.hstack([np.eye(3), np.zeros((3, 3))])
    kf.R = np.eye(3) * p.meas_sigma_m**2
    z = np.array([[3.6, 2.1, -6.0], [4.0, 1.0, -5.5]])
    t_det = np.array([0.1, 0.13])
    got = gate_all(kf.x[None], kf.P[None], np.array([0.0]), z[None], t_det, 16.0, kf.R[0, 0])[0]
    for j, dt in enumerate(t_det):
        x = cv_F(dt) @ kf.x
        P = cv_F(dt) @ kf.P @ cv_F(dt).T + cv_Q(dt, 16.0)
        S = kf.H @ P @ kf.H.T + kf.R
        y = z[j] - kf.H @ x
        assert abs(got[j] - y @ np.linalg.solve(S, y)) < 1e-9


def test_cv_process_noise_composes_over_split_intervals():
    a, b = 0.04, 0.11
    Q = cv_F(b) @ cv_Q(a, 9.0) @ cv_F(b).T + cv_Q(b, 9.0)
    np.testing.assert_allclose(Q, cv_Q(a + b, 9.0), atol=1e-12)


def test_near_side_inliers_drop_off_side_measurements():
    x = np.linspace(-50, 50, 30)
    zs = np.column_stack([x, np.full(30, 6.6), np.full(30, -6.0)])
    bad = [0, 1, 2, 27, 28, 29, 14]
    zs[bad, 1] += np.array([0.6, 0.4, 0.3, 0.3, 0.5, 0.7, 0.2])  # roof/front samples: always farther out
    keep = near_side_inliers(zs)
    assert not keep[bad].any() and keep.sum() == 30 - len(bad)
