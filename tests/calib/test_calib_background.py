"""Static background from the first frames; moving points against it; heal and relearn."""

from __future__ import annotations

import numpy as np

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
