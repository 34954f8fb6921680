"""Kalman tracks: gating, assignment, birth/death, RTS smoothing, near-side line inliers."""

from __future__ import annotations

import numpy as np
import pytest
from filterpy.common import Q_continuous_white_noise
from filterpy.kalman import KalmanFilter, rts_smoother

from calib.detection import Detections
from calib.params import CentrelineParams, Wen2023Params
from calib.tracking import Track, Tracker, cv_F, cv_Q, gate_all, near_side_inliers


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


def _filterpy_cv(x0, P0, meas_var):
    """An independent constant-velocity filter: filterpy's KalmanFilter with F written out here and
    filterpy's own continuous white-noise Q (state [x, y, z, vx, vy, vz])."""
    kf = KalmanFilter(dim_x=6, dim_z=3)
    kf.x, kf.P = np.array(x0, float), np.array(P0, float)
    kf.H = np.hstack([np.eye(3), np.zeros((3, 3))])
    kf.R = np.eye(3) * meas_var
    return kf


def _F(dt):
    return np.block([[np.eye(3), dt * np.eye(3)], [np.zeros((3, 3)), np.eye(3)]])


def _Q(dt, accel_var):
    return Q_continuous_white_noise(dim=2, dt=dt, spectral_density=accel_var, block_size=3, order_by_dim=False)


def test_cv_model_is_filterpys_continuous_white_noise():
    for dt in (0.0, 0.03, 0.1, 0.37):
        np.testing.assert_array_equal(cv_F(dt), _F(dt))
        np.testing.assert_allclose(cv_Q(dt, 9.0), _Q(dt, 9.0), rtol=1e-12, atol=1e-15)
    assert cv_Q(0.1, 9.0)[3, 3] == pytest.approx(0.9)  # velocity variance grows as accel_var * dt


def test_gate_all_matches_filterpy_prediction():
    p = Wen2023Params()
    x0 = np.array([1.0, 2.0, -6.0, 25.0, 0.5, 0.0])
    P0 = np.diag([0.02, 0.03, 0.01, 4.0, 1.0, 0.5])
    P0[0, 3] = P0[3, 0] = 0.1
    z = np.array([[3.6, 2.1, -6.0], [4.0, 1.0, -5.5]])
    t_det = np.array([0.1, 0.13])
    got = gate_all(x0[None], P0[None], np.array([0.0]), z[None], t_det, 16.0, p.meas_sigma_m**2)[0]
    for j, dt in enumerate(t_det):  # filterpy predicts to each detection's own time and measures it
        kf = _filterpy_cv(x0, P0, p.meas_sigma_m**2)
        kf.predict(F=_F(dt), Q=_Q(dt, 16.0))
        kf.update(z[j])
        assert got[j] == pytest.approx(kf.mahalanobis**2, rel=1e-9)
    # the process noise matters here: without it this distance is ~20 % larger
    kf = _filterpy_cv(x0, P0, p.meas_sigma_m**2)
    kf.predict(F=_F(0.13), Q=np.zeros((6, 6)))
    kf.update(z[1])
    assert kf.mahalanobis**2 > 1.1 * got[1]


def test_tracker_filter_is_filterpys_with_process_noise():
    """One vehicle through Tracker.step: the live track's state and covariance are those of filterpy's
    KalmanFilter driven with the same detections and filterpy's Q (so Q = 0 anywhere on the way fails)."""
    p = Wen2023Params()
    tr = Tracker(p)
    rng = np.random.default_rng(5)
    ref, t_prev = None, None
    for k in range(12):
        t_rel = 0.02 + 0.006 * k  # the vehicle is seen at a different instant of each sweep
        t = 0.1 * k + t_rel
        z = np.array([-30.0 + 24.0 * t + 0.4 * t**2, 7.0, -6.0]) + rng.normal(0, 0.05, 3)  # accelerating
        tr.step(_dets([z], t_rel), 0.1 * k)
        if ref is None:
            ref = _filterpy_cv(np.r_[z, 0, 0, 0], np.diag([p.meas_sigma_m**2] * 3 + [p.init_speed_sigma_mps**2] * 3),
                               p.meas_sigma_m**2)
        else:
            ref.predict(F=_F(t - t_prev), Q=_Q(t - t_prev, p.accel_sigma_mps2**2))
            ref.update(z)
        t_prev = t
    (trk,) = tr.tracks
    assert trk.hits == 12
    np.testing.assert_allclose(trk.x, ref.x, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(trk.P, ref.P, rtol=1e-9, atol=1e-12)
    assert trk.x[3] == pytest.approx(24.0 + 0.8 * 1.1, abs=1.0)  # about the true speed at the end


def test_smoothed_track_is_filterpys_filter_then_rts_smoother():
    """A finished track's trajectory: filterpy's KalmanFilter over its measurements (uneven intervals, one
    repeated instant), then filterpy's rts_smoother, to 1e-9; the smoother moves the states (it is on)."""
    p = Wen2023Params()
    rng = np.random.default_rng(3)
    ts = np.cumsum(np.r_[0.0, rng.uniform(0.08, 0.12, 24)])
    ts[7] = ts[6]  # two detections stamped alike: dt = 0
    zs = np.column_stack([-30.0 + 22.0 * ts + 0.3 * ts**2, 6.6 + 0.01 * ts, np.full(ts.size, -6.0)])
    zs += rng.normal(0, 1, zs.shape) * [0.05, 0.002, 0.002]  # sideways within the near-side line's gate
    trk = Track(0, zs[0], ts[0], "near_side", p)
    for z, t in zip(zs[1:], ts[1:]):
        trk.update(z, t, p.accel_sigma_mps2**2)
    got = trk.smoothed()
    kf = _filterpy_cv(np.r_[zs[0], 0, 0, 0], trk.P0, p.meas_sigma_m**2)
    Xs, Ps, Fs, Qs = [kf.x.copy()], [kf.P.copy()], [], []
    for k in range(1, ts.size):
        dt = ts[k] - ts[k - 1]
        Fs.append(_F(dt))
        Qs.append(_Q(dt, p.accel_sigma_mps2**2))
        kf.predict(F=Fs[-1], Q=Qs[-1])
        kf.update(zs[k])
        Xs.append(kf.x.copy())
        Ps.append(kf.P.copy())
    xs, _, _, _ = rts_smoother(np.array(Xs), np.array(Ps), np.array(Fs), np.array(Qs))
    assert got.positions.shape == (ts.size, 3)  # nothing dropped: every measurement is on the near side
    np.testing.assert_allclose(got.positions, xs[:, :3], rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(got.velocities, xs[:, 3:], rtol=1e-9, atol=1e-9)
    assert np.abs(got.positions - np.array(Xs)[:, :3]).max() > 1e-3  # smoothed, not just filtered


def test_cv_process_noise_composes_over_split_intervals():
    a, b = 0.04, 0.11
    Q = cv_F(b) @ cv_Q(a, 9.0) @ cv_F(b).T + cv_Q(b, 9.0)
    np.testing.assert_allclose(Q, cv_Q(a + b, 9.0), atol=1e-12)
    assert np.linalg.eigvalsh(cv_Q(a + b, 9.0)).min() > 0  # and is noise: Q = 0 composes trivially


def test_near_side_inliers_drop_off_side_measurements():
    x = np.linspace(-50, 50, 30)
    zs = np.column_stack([x, np.full(30, 6.6), np.full(30, -6.0)])
    bad = [0, 1, 2, 27, 28, 29, 14]
    zs[bad, 1] += np.array([0.6, 0.4, 0.3, 0.3, 0.5, 0.7, 0.2])  # roof/front samples: always farther out
    keep = near_side_inliers(zs)
    assert not keep[bad].any() and keep.sum() == 30 - len(bad)

def _bend_track(turn: bool, along_m: float) -> np.ndarray:
    """The smoothed near side of a car on a 100 m bend at 15 m/s, 4 s (60 m), measured across a fixed
    heading u = x (the bootstrap's) from a band of side points along_m ahead of the reported point (2 m: the
    front corner's): each measurement lies along_m tan θ across off the side, θ the car's turn from x
    (-17..17°). (n, 3)."""
    p = CentrelineParams.from_overrides(near_side_turn=turn)
    R, v = 100.0, 15.0
    ts = np.arange(0.0, 4.0, 0.1)
    th = (v * ts - 30.0) / R
    side = np.column_stack([R * np.sin(th), 6.6 + R * (1 - np.cos(th)), np.full(ts.size, -6.0)])
    u, w = np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])
    zs = side + (along_m * np.tan(th))[:, None] * w
    trk = Track(0, zs[0], ts[0], "near_side", p, u, side=(u, w, along_m))
    for z, t in zip(zs[1:], ts[1:]):
        trk.update(z, t, p.accel_sigma_mps2**2, side=(u, w, along_m))
    return trk.smoothed().positions


def test_a_near_side_measured_across_a_heading_the_car_turns_from_is_moved_onto_its_own():
    exact = _bend_track(False, 0.0)  # the side itself, smoothed
    assert np.abs(_bend_track(False, 2.0)[:, 1] - exact[:, 1]).max() > 0.5  # 2 m x tan 17°
    # moved by the turn of the track's own velocities: the measured track turns with its error (a κ, 1.1°
    # here), which a second pass takes out; what is left is the quadratic's miss of the turn at the ends
    assert np.abs(_bend_track(True, 2.0)[:, 1] - exact[:, 1]).max() < 0.01
