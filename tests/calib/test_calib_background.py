"""Static background from the first frames; moving points against it; heal and relearn."""

from __future__ import annotations

import numpy as np
import pytest

from calib.background import RangeBackground
from tools.bench_calib import SyntheticRoad, Vehicle

COLS = 512


def _pix(scan):
    az = np.mod(np.arctan2(scan.points[:, 1], scan.points[:, 0]), 2 * np.pi)
    col = np.rint(az / (2 * np.pi / COLS)).astype(np.int64) % COLS
    return scan.ring.astype(np.int64) * COLS + col, np.linalg.norm(scan.points, axis=1)


def _learned(road, frames=5):
    bg = RangeBackground(road.beams, COLS, frames, 0.3, 0.05)
    for k in range(frames):
        fg, changed = bg.classify(*_pix(road.frame(0.1 * k, [])))
        assert fg is None and not changed
    assert bg.ready
    return bg


def test_moving_vehicle_points_are_foreground_and_the_road_is_not():
    road = SyntheticRoad((4.0, 10.0, 6.0), beams=32, columns=COLS, range_noise_m=0.03,
                         rng=np.random.default_rng(0))
    bg = _learned(road)
    cars = [Vehicle(x0_m=-5.0, y_m=7.5, speed_mps=25.0), Vehicle(x0_m=-48.0, y_m=4.0, speed_mps=28.0)]
    s = road.frame(1.0, cars)
    fg, changed = bg.classify(*_pix(s))
    veh = s.instance >= 0
    assert not changed and veh.sum() > 30
    assert fg[veh].mean() > 0.9  # only the lowest few cm of a car lie within the margin of the road
    assert fg[~veh].sum() == 0


def test_a_moved_scene_is_reported_after_two_frames():
    road = SyntheticRoad((4.0, 10.0, 6.0), beams=32, columns=COLS)
    bg = _learned(road)
    road.set_mount((4.0, 11.0, 6.0))  # the mount tipped 1°
    flags = [bg.classify(*_pix(road.frame(1.0 + 0.1 * k, [])))[1] for k in range(2)]
    assert flags == [False, True]


def test_a_parked_car_that_leaves_heals_the_background():
    road = SyntheticRoad((0.0, 0.0, 0.0), beams=32, columns=COLS)
    parked = [Vehicle(x0_m=12.0, y_m=7.5, speed_mps=0.0)]
    bg = RangeBackground(road.beams, COLS, 3, 0.3, 0.05)
    for k in range(3):
        bg.classify(*_pix(road.frame(0.1 * k, parked)))
    s = road.frame(1.0, [])  # it drove off: the road behind it is farther than the learned car
    fg, changed = bg.classify(*_pix(s))
    assert not changed and fg.sum() == 0
    fg2, _ = bg.classify(*_pix(road.frame(1.1, [Vehicle(x0_m=12.0, y_m=7.5, speed_mps=0.0)])))
    assert fg2.sum() > 20  # a car there now stands out against the healed road


@pytest.mark.parametrize("calibrator", ["wen2023", "centreline"])
def test_a_moved_mount_relearns_the_background_and_then_sees_vehicles_again(calibrator):
    """The relearn path end to end: a mount tipped by 1 deg at 1.0 s is flagged on its second frame, the
    background is learned anew over background_frames (5) frames, and then a vehicle is foreground again
    and the road plane is the new mount's."""
    from calib_synth import run_stream

    car = [Vehicle(x0_m=-80.0, y_m=7.5, speed_mps=30.0)]  # in view from ~1.5 s on
    r = run_stream((4.0, 10.0, 6.0), vehicles=car, duration_s=3.0, bump_at_s=1.0, bump_rpy_deg=(4.0, 11.0, 6.0),
                   calibrator=calibrator)
    events = [e.diagnostics.events for e in r.estimates]
    ready = [e.diagnostics.background_ready for e in r.estimates]
    flagged = [k for k, ev in enumerate(events) if "background relearn" in ev]
    assert flagged == [11]  # frames 10 and 11 are the tipped mount's first two
    assert ready[5:11] == [True] * 6 and ready[11:16] == [False] * 5 and all(ready[16:])
    assert max(e.diagnostics.n_foreground for e in r.estimates[17:]) > 30
    n = r.final.diagnostics.ground_normal
    assert np.degrees(np.arccos(min(1.0, float(n @ r.R_true[-1][2])))) < 0.01


def test_classify_kernels_match_numpy():
    """Foreground, heal and the healed thresholds are what the numpy expressions give (float32 margins,
    the last point of a pixel wins), and points without a pixel (-1) are neither."""
    road = SyntheticRoad((0.0, 0.0, 0.0), beams=32, columns=COLS, range_noise_m=0.03,
                         rng=np.random.default_rng(1))
    parked = [Vehicle(x0_m=12.0, y_m=7.5, speed_mps=0.0)]
    bg = RangeBackground(road.beams, COLS, 3, 0.3, 0.05)
    for k in range(3):
        bg.classify(*_pix(road.frame(0.1 * k, parked)))
    pixel, range_m = _pix(road.frame(1.0, [Vehicle(x0_m=-20.0, y_m=4.0, speed_mps=0.0)]))
    range_m = range_m.astype(np.float32)
    pixel[::50] = -1
    flat_bg, thr = bg._bg.reshape(-1).copy(), bg._thr.copy()
    ok = pixel >= 0
    want_fg = np.zeros(pixel.size, bool)
    want_fg[ok] = range_m[ok] < thr.reshape(-1)[pixel[ok]]
    farther = ok & (range_m > np.where(ok, flat_bg[np.maximum(pixel, 0)], 0) + np.float32(0.3))
    assert 0 < farther.sum() < 0.05 * ok.sum()  # the parked car left: a heal, not a moved scene
    flat_bg[pixel[farther]] = range_m[farther]
    bgi = np.where(np.isfinite(flat_bg), flat_bg, np.inf).reshape(bg.shape)
    want_thr = np.minimum(np.minimum(bgi, np.roll(bgi, 1, axis=1)), np.roll(bgi, -1, axis=1)) - 0.3
    fg, changed = bg.classify(pixel, range_m)
    assert not changed
    np.testing.assert_array_equal(fg, want_fg)
    np.testing.assert_array_equal(bg._bg.reshape(-1), flat_bg)
    np.testing.assert_array_equal(bg._thr, want_thr)
