"""Per-vehicle directions and their statistics."""

from __future__ import annotations

import numpy as np

from calib.directions import DirectionStats, VehicleDirection, track_direction

UP = np.array([0.0, 0.0, 1.0])


def _unit(deg):
    a = np.radians(deg)
    return np.array([np.cos(a), np.sin(a), 0.0])


def test_straight_track_direction_span_and_residual():
    t = np.arange(30) * 0.1
    pos = np.outer(t * 27.0, _unit(6.0)) + [0.0, 7.0, -6.0]
    vd = track_direction(pos, t)
    np.testing.assert_allclose(vd.direction, _unit(6.0), atol=1e-12)
    assert abs(vd.span_m - 27.0 * 2.9) < 1e-9 and vd.rms_m < 1e-9 and abs(vd.speed_mps - 27.0) < 1e-9
    back = track_direction(pos[::-1], t)  # the other way: the same line, the opposite sign
    np.testing.assert_allclose(back.direction, -_unit(6.0), atol=1e-12)


def test_lane_change_shows_as_residual():
    t = np.arange(50) * 0.1
    y = 7.0 + 3.5 * np.clip((t - 1.5) / 2.5, 0, 1)
    pos = np.column_stack([t * 27.0, y, np.full_like(t, -6.0)])
    assert track_direction(pos, t).rms_m > 0.3  # vs the 0.1 m default straightness limit


def test_two_way_folding_gate_and_generations():
    ds = DirectionStats(min_vehicles=3, gate_deg=2.0)
    vd = lambda deg, span=60.0: VehicleDirection(_unit(deg), span, 0.0, 27.0)
    for deg in (9.0, 11.0, 190.0):  # the last drives the other way
        ds.add(vd(deg), 0, UP)
    np.testing.assert_allclose(ds.mean(), _unit(10.0), atol=1e-9)
    # a worse bootstrap generation is superseded by min_vehicles directions of the next one
    for deg in (8.5, 8.5, 188.5):
        ds.add(vd(deg), 1, UP)
    np.testing.assert_allclose(ds.mean(), _unit(8.5), atol=1e-9)
    assert ds.count == 3 and ds.fitted == 6 and ds.next_generation() == 2
    ok, res = ds.add(vd(12.0), 2, UP)  # 3.5° off: an outlier
    assert not ok and abs(res - 3.5) < 1e-9 and ds.outliers == 1
    np.testing.assert_allclose(ds.mean(), _unit(8.5), atol=1e-9)
    assert ds.mean()[0] > 0  # positive sensor-x component
    assert 0.0 <= ds.spread_deg() < 1e-3


def test_on_a_bend_the_tangent_at_the_station_is_found_from_a_track_ending_short_of_it():
    # a 300 m radius bend; the sensor at the origin, 8 m from the lane at the station (x = 0), sees the
    # vehicle from 70 m to 20 m before the station only
    R, t = 300.0, np.arange(26) * 0.1
    s = -70.0 + 20.0 * t  # arc length from the station
    phi = s / R
    pos = np.column_stack([R * np.sin(phi), 8.0 + R * (1 - np.cos(phi)), np.full_like(s, -6.0)])
    vd = track_direction(pos, t, UP)
    assert vd.rms_m > 0.1  # a chord does not fit it
    assert vd.curved and vd.curve_rms_m < 0.01 and vd.bend_sign == -1.0  # bending away from the sensor
    station_tangent = np.array([1.0, 0.0, 0.0])
    assert np.degrees(np.arccos(vd.tangent @ station_tangent)) < 0.05
    assert np.degrees(np.arccos(vd.direction @ station_tangent)) > 5.0  # the chord is off by ~8.6°
    straight = track_direction(np.column_stack([s, np.full_like(s, 8.0), np.full_like(s, -6.0)]), t, UP)
    assert not straight.curved
