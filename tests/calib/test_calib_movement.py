"""Which movement the centreline calibrator bootstraps X from: the road the sensor is mounted beside, the
nearest that two tracks agree on, even when its traffic is broken into pieces too short to fit
(calib.centreline: `_nearest_movement`)."""

from __future__ import annotations

import numpy as np
from calib_synth import centreline_on_flat_ground

from calib.centreline import Centreline
from calib.tracking import FinishedTrack

HEIGHT_M = 6.0
SPEED_MPS = 13.0


def _drive(start: tuple[float, float], heading_deg: float, span_m: float, t0: float) -> FinishedTrack:
    """A straight bootstrap track from start (x, y) along heading_deg, span_m long, SPEED_MPS every 0.1 s."""
    u = np.array([np.cos(np.radians(heading_deg)), np.sin(np.radians(heading_deg)), 0.0])
    s = np.arange(0.0, span_m + 1e-9, SPEED_MPS * 0.1)
    p = np.array([start[0], start[1], -HEIGHT_M]) + np.outer(s, u)
    return FinishedTrack(0, p, np.tile(SPEED_MPS * u, (s.size, 1)), t0 + s / SPEED_MPS, "nearest", 0)


def _yaw_deg(x: np.ndarray) -> float:
    return float(np.degrees(np.arctan2(x[1], x[0])))


def _junction_corner(approach: bool) -> Centreline:
    """The corner of a signalised tee's approach (the 3-arm `junctions` cells at the stop line): the
    approach 4 m off, its vehicles braking for the red in 16-18 m pieces (when `approach`); the far side's
    outbound traffic 17 m off, one drive; the stem's traffic flowing past 8 m off, along -y."""
    cal = centreline_on_flat_ground(HEIGHT_M)
    tracks = []
    if approach:
        tracks += [_drive((-70.0, 4.0), 0.0, 18.0, 3.7), _drive((-36.0, 4.0), 0.0, 16.0, 6.2)]
    tracks += [_drive((-15.0, 17.0), 180.0, 66.0, 2.1)]
    tracks += [_drive((8.0, -18.0), -90.0, 55.0, t0) for t0 in (3.2, 5.8, 13.4, 14.5)]
    for trk in tracks:
        cal._finish_vehicle(trk, [])
    return cal


def test_a_junction_approach_broken_by_the_red_is_the_road_not_the_crossing_traffic_beside_it():
    # the approach's pieces are no vehicles to fit (shorter than min_track_span_m) but show its line, 4 m
    # off: the stem's drives, farther out, are another road, and X stays the approach's
    cal = _junction_corner(approach=True)
    assert cal._dirs.count == 1
    assert abs(_yaw_deg(cal._x())) < 0.5 or abs(abs(_yaw_deg(cal._x())) - 180.0) < 0.5


def test_without_the_approach_the_nearest_flowing_movement_is_taken():
    # nothing nearer than the stem flows: its drives, seen twice as often as X's, replace it
    cal = _junction_corner(approach=False)
    assert abs(abs(_yaw_deg(cal._x())) - 90.0) < 0.5


def test_the_road_beside_the_sensor_replaces_crossing_traffic_fitted_before_it():
    # a priority junction 30 m ahead: the minor road's vehicles, 38 m off, are the first four fitted; two
    # drives of the major road beside the sensor, 15 m off, replace them at once, the drives farther out
    # not counting against them
    cal = centreline_on_flat_ground(HEIGHT_M)
    for t0 in (2.0, 3.0, 4.0, 5.0):
        cal._finish_vehicle(_drive((38.0, -20.0), 90.0, 40.0, t0), [])
    assert abs(abs(_yaw_deg(cal._x())) - 90.0) < 0.5
    for t0 in (7.0, 9.0):
        cal._finish_vehicle(_drive((30.0, 15.5), 180.0, 60.0, t0), [])
    assert abs(_yaw_deg(cal._x())) < 0.5 or abs(abs(_yaw_deg(cal._x())) - 180.0) < 0.5


def test_drives_beside_the_sensor_that_scatter_like_a_bends_chords_do_not_replace_x():
    # the two drives beside the sensor of the last test, but 5 deg apart (chords of an S-curve's bends
    # seen at its inflection, where a road's straight drives agree within tenths of a degree): no restart
    # from them, the drives fitted first stay and X with them
    cal = centreline_on_flat_ground(HEIGHT_M)
    for t0 in (2.0, 3.0, 4.0, 5.0):
        cal._finish_vehicle(_drive((38.0, -20.0), 90.0, 40.0, t0), [])
    for t0, heading_deg in ((7.0, 177.5), (9.0, 182.5)):
        cal._finish_vehicle(_drive((30.0, 15.5), heading_deg, 60.0, t0), [])
    assert len(cal._straight) == 6 and cal._dirs.fitted == 4
    assert abs(abs(_yaw_deg(cal._x())) - 90.0) < 0.5
