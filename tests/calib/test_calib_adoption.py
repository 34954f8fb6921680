"""Which road fit the centreline calibrator takes its X from: not one the vehicles' own directions
contradict, nor a first one less certain than the gate the directions are held to (calib.centreline)."""

from __future__ import annotations

import numpy as np
from calib_synth import centreline_on_flat_ground

from calib.centreline import HOLD_RATIO, Centreline
from calib.tracking import FinishedTrack

HEIGHT_M = 6.0
SPEED_MPS = 20.0


def _calibrator_on_flat_ground() -> tuple[Centreline, np.ndarray]:
    cal = centreline_on_flat_ground(HEIGHT_M)
    return cal, cal._front.ground.normal


def _bend_tracks(radius_m: float, inside_m: float, spans: list[tuple[float, float]], lanes=(0.0, 3.5), n=4):
    """Near-side tracks on a bend of radius_m whose centre is on the sensor's side (inside_m from the
    reference lane at the station, heading +x there), each seen over the arc-length spans (from the
    station), one lane per vehicle in turn, at SPEED_MPS every 0.1 s, on the road plane."""
    out = []
    for k in range(n):
        r = radius_m + lanes[k % len(lanes)]
        for a, b in spans:
            s = np.arange(a, b, SPEED_MPS * 0.1)
            th = s / radius_m
            p = np.column_stack([r * np.sin(th), radius_m - inside_m - r * np.cos(th), np.full(s.size, -HEIGHT_M)])
            v = SPEED_MPS * np.column_stack([np.cos(th), np.sin(th), np.zeros(s.size)])
            out.append(FinishedTrack(len(out), p, v, 10.0 * k + s / SPEED_MPS, "near_side", 0))
    return out


def _drive(cal: Centreline, tracks: list[FinishedTrack]) -> None:
    """The tracks finish, in turn, as the calibrator's own would."""
    for trk in tracks:
        cal._finish_vehicle(trk, [])


def _refit(cal: Centreline, normal: np.ndarray):
    """The road model's fit from the current X, as `Centreline.update` refits."""
    return cal._road.fit(cal._front.in_plane(cal._x()), normal)


def _yaw_deg(x: np.ndarray) -> float:
    return float(np.degrees(np.arctan2(x[1], x[0])))


def test_a_line_through_tracks_seen_beyond_a_tight_bend_is_not_adopted():
    # a sensor 10 m inside a 100 m bend sees its first vehicles only beyond the station (the approach
    # fragmented); three tracks carry no shape term, and their line is turned by the curve they sample
    cal, normal = _calibrator_on_flat_ground()
    _drive(cal, _bend_tracks(100.0, 10.0, [(15.0, 40.0)], n=6))
    # the first three make the bend (most recent vehicles curve), the third's circle tangent seeds X, and
    # the model takes the drives after it
    assert len(cal._road.tracks) == 3 and cal._dirs.count == 4
    new = _refit(cal, normal)
    assert new is not None and new.columns == (0,)
    # the line's slope is the chord's over 15-40 m (turned 15.5 deg); its own sigma, from its misfit over
    # half the window, is a fraction of that (0.57 deg): only the vehicles' circle tangents (true +x) tell
    assert 15.0 < _yaw_deg(new.tangent) < 16.0 and new.sigma_deg() < 1.0
    assert abs(_yaw_deg(cal._x())) < 0.3
    assert cal._adopted(new, normal) is None


def test_a_fit_the_directions_agree_with_is_adopted():
    # the same vehicles seen on both sides of a 400 m bend's station: the fit holds the tangent
    cal, normal = _calibrator_on_flat_ground()
    _drive(cal, _bend_tracks(400.0, 10.0, [(-45.0, -15.0), (15.0, 45.0)], n=6))
    new = _refit(cal, normal)
    assert new is not None and abs(_yaw_deg(new.tangent)) < 0.05
    assert cal._adopted(new, normal) is new


def test_a_first_fit_less_certain_than_the_directions_gate_waits_for_more_vehicles():
    # both sides of a 100 m bend's station: five trajectories carry a line only, which misses the arcs by
    # metres (its own sigma says so: beyond the 2 deg gate the directions are held to); seven carry s²
    for n, adopted in ((4, False), (5, True)):
        cal, normal = _calibrator_on_flat_ground()
        _drive(cal, _bend_tracks(100.0, 10.0, [(-40.0, -15.0), (15.0, 40.0)], n=n))
        new = _refit(cal, normal)
        assert new is not None and new.columns == ((0, 1) if adopted else (0,))
        assert (new.sigma_deg() > cal.params.dir_gate_deg) != adopted
        assert cal._adopted(new, normal) is (new if adopted else None)
        if adopted:
            assert abs(_yaw_deg(new.tangent)) < 0.05


def test_a_refit_far_less_certain_than_the_fit_in_use_does_not_replace_it():
    # six vehicles on both sides of a 400 m bend's station fit its curvature and tangent; a refit on three
    # of them carries a line only, whose misfit over the bend makes it thousands of times less certain
    # (and 0.14 deg off) while the directions do not contradict it: the fit in use stays, and the other
    # way round the certain one replaces it
    cal, normal = _calibrator_on_flat_ground()
    both = _bend_tracks(400.0, 10.0, [(-45.0, -15.0), (15.0, 45.0)], n=6)
    _drive(cal, both)
    sure = _refit(cal, normal)
    cal._road.reset()
    for trk in both[:6]:
        cal._road.add(trk.positions, trk.times)
    vague = _refit(cal, normal)
    assert sure.columns == (0, 1) and vague.columns == (0,)
    assert vague.sigma_deg() > HOLD_RATIO * sure.sigma_deg() and 0.1 < abs(_yaw_deg(vague.tangent)) < 0.2
    assert not cal._gross(vague, normal) and not cal._gross(sure, normal)
    cal._fit = sure
    assert cal._adopted(vague, normal) is sure
    cal._fit = vague
    assert cal._adopted(sure, normal) is sure


def test_a_refit_less_certain_than_the_directions_gate_does_not_replace_a_contradicted_fit():
    # the fit in use is the line through tracks beyond a 100 m bend's station (15.5 deg off: the vehicles'
    # circle tangents contradict it); a refit through four trajectories on both sides is a line whose own
    # sigma is beyond the 2 deg gate: it says less than the gate, as a first fit would, and is not taken
    cal, normal = _calibrator_on_flat_ground()
    _drive(cal, _bend_tracks(100.0, 10.0, [(-40.0, -15.0), (15.0, 40.0)], n=4))
    vague = _refit(cal, normal)
    cal._road.reset()
    for trk in _bend_tracks(100.0, 10.0, [(15.0, 40.0)], n=6)[3:]:
        cal._road.add(trk.positions, trk.times)
    wrong = _refit(cal, normal)
    assert vague.sigma_deg() > cal.params.dir_gate_deg and not cal._gross(vague, normal)
    assert 15.0 < _yaw_deg(wrong.tangent) < 16.0 and cal._gross(wrong, normal)
    cal._fit = wrong
    assert cal._adopted(vague, normal) is wrong
