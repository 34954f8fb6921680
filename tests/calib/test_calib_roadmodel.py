"""The centreline road model: one shape through many trajectories, its tangent at the station, the
vehicles joined across the blind zone, and the road surface under the traffic (calib.roadsurface)."""

from __future__ import annotations

import numpy as np
import pytest

from calib.roadmodel import (
    _ACROSS,
    RoadFit,
    RoadModel,
    _arc,
    _design,
    _design_slope,
    _join_across_station,
    _slope_row,
)
from calib.roadsurface import RoadSurface

UP = np.array([0.0, 0.0, 1.0])
X = np.array([1.0, 0.0, 0.0])


def _rotz(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])


def _lane(heading, offset_m, s, rng, wander_m=0.02):
    """Points of one drive along a lane `offset_m` left of the sensor whose heading (rad) at arc length s
    (from the station) is heading(s); a driver keeps their own line (offset) and wanders a little."""
    th = heading(s)
    mid = heading(np.concatenate([[s[0]], (s[1:] + s[:-1]) / 2.0]))  # midpoint rule: no lag of half a step
    ds = np.diff(s, prepend=s[0])
    x = np.cumsum(np.cos(mid) * ds)
    y = np.cumsum(np.sin(mid) * ds)
    i0 = int(np.argmin(np.abs(s)))
    x, y = x - x[i0], y - y[i0]
    nrm = np.column_stack([-np.sin(th), np.cos(th)])
    off = offset_m + rng.normal(0, 0.15) + rng.normal(0, wander_m, s.size)
    return np.column_stack([x + off * nrm[:, 0], y + off * nrm[:, 1], np.full(s.size, -6.0)])


SPEED_MPS = 20.0


def _fill(model, heading, rng, lanes=(5.0, 8.5), n=30, blind_m=14.0, mount_deg=0.0, headway_s=3.0,
          reach_m=70.0, beyond=True, wander_m=0.02, centre_m=0.0):
    """Tracks broken by the blind zone: approaching and leaving halves are separate trajectories (vehicle k
    passes the station at k · headway_s, at SPEED_MPS), seen out to reach_m; beyond=False: the approach only.
    heading is the road's centre line's, centre_m left of the sensor's foot; lanes are offsets from it."""
    s_full = np.arange(-reach_m, reach_m, 2.5)
    R = _rotz(mount_deg)
    for k in range(n):
        p = _lane(heading, lanes[k % len(lanes)], s_full, rng, wander_m) + [0.0, centre_m, 0.0]
        t = k * headway_s + s_full / SPEED_MPS
        for half in (s_full < -blind_m, s_full > blind_m)[:2 if beyond else 1]:
            model.add(p[half] @ R.T, t[half])


@pytest.mark.parametrize("radius_m", [100.0, 300.0, -150.0])
def test_arc_tangent_at_the_station_from_tracks_broken_by_the_blind_zone(radius_m):
    rng = np.random.default_rng(1)
    model = RoadModel()
    _fill(model, lambda s: s / radius_m, rng, mount_deg=7.0)
    fit = model.fit(_rotz(7.0) @ _rotz(2.0) @ X, UP)  # started 2 deg off
    truth = _rotz(7.0) @ X
    err = np.degrees(np.arccos(np.clip(fit.tangent @ truth, -1, 1)))
    assert err < 0.01
    assert fit.rejected == 0 and fit.tracks == 30  # each vehicle's halves joined across the blind zone
    # the fit's own sigma: 0.0102 deg on the 150 m arc, whose quartic (x⁴/8R³, 0.23 m 50 m out) a curvature
    # jump 22 m out takes up when a one-sided curvature enters first (s⁴ does not enter beside a jump)
    assert 0.0 < np.degrees(fit.slope_sigma_rad) < 0.015


def test_s_curve_inflection_off_the_station_is_found_in_the_blind_zone():
    # curvature +1/250 before s0 = 3 m, -1/250 after: the heading's extreme is 3/250 rad (0.69 deg) from the
    # tangent at the station, which a curvature jump fixed at s = 0 would report (measured here: 0.12 deg,
    # the polynomial's limit over the 50 m window: 0.06 while s⁴ could join the kink, which carried one
    # side's shape into the other on real S-curves, the catalogue's 0.20 deg off)
    rng = np.random.default_rng(2)
    model = RoadModel()
    s0, R = 3.0, 250.0
    _fill(model, lambda s: (np.minimum(s, s0) - np.maximum(s - s0, 0.0)) / R - 0.0, rng, lanes=(-1.75, 1.75),
          centre_m=6.75)  # the bends are alike about the road's centre line, 6.75 m out
    fit = model.fit(_rotz(1.0) @ X, UP)
    truth_heading = 0.0  # heading(0) = 0 by construction
    err = abs(np.degrees(np.arctan2(fit.tangent[1], fit.tangent[0])) - truth_heading)
    assert err < 0.15  # well within the 0.69 deg a jump fixed at the station would miss by


@pytest.mark.parametrize("seed", [1, 3, 5])
def test_an_inflection_in_the_blind_zone_is_not_taken_for_a_cubic(seed):
    # curvature +1/400 before s0 = 1.5 m, -1/400 after, 10 drives, nothing seen within 18 m: a cubic
    # (curvature through zero at the station) entered before the jump could be placed, a curvature
    # jump beside it took up the rest, and the tangent ended 2.1 deg off on these seeds. The sign change
    # placed in the gap fits better with fewer terms; the heading at the station is 0 by construction, and
    # the jump's place (±0.25 m of 1.5 m over 400 m: 0.04 deg) and the drivers' wander leave < 0.15 deg
    rng = np.random.default_rng(seed)
    model = RoadModel()
    s0, R = 1.5, 400.0
    _fill(model, lambda s: (np.minimum(s, s0) - np.maximum(s - s0, 0.0)) / R, rng, n=10, blind_m=18.0)
    fit = model.fit(_rotz(1.0) @ X, UP)
    assert 3 in fit.columns and 5 not in fit.columns  # the sign change, not the cubic
    assert abs(np.degrees(np.arctan2(fit.tangent[1], fit.tangent[0]))) < 0.15


@pytest.mark.parametrize("exit_", [False, True])
def test_a_bend_entry_or_exit_in_the_blind_zone_keeps_the_straight_side_straight(exit_):
    # straight until s0 = 4 m past the station, then 1/400 m (an entry), or the mirror image (an exit), with
    # nothing seen within 18 m of the station (a 6 m mount). With a curvature free on each side the
    # straight side bent to suit the arc and the jump's place (0.10 and 0.055 deg off on these data): a
    # curvature that starts at s0 keeps the straight side straight, and the heading at the station (0 by
    # construction) is the straight's. Bound: 16 drives wandering 2 cm give 0.005-0.016 deg over seeds.
    rng = np.random.default_rng(8)
    model = RoadModel()
    s0, R = 4.0, 400.0
    heading = (lambda s: np.minimum(s + s0, 0.0) / R) if exit_ else (lambda s: np.maximum(s - s0, 0.0) / R)
    _fill(model, heading, rng, n=16, blind_m=18.0)
    fit = model.fit(_rotz(1.0) @ X, UP)
    err = abs(np.degrees(np.arctan2(fit.tangent[1], fit.tangent[0])))
    assert err < 0.03
    assert fit.columns == (0, 10 if exit_ else 8)  # the slope and the one-sided curvature only
    assert fit.s0 == pytest.approx(-s0 if exit_ else s0, abs=1.5)


def test_positions_off_the_shape_at_a_far_approach_are_trimmed():
    # every third drive a truck: its near side is its cab's, 8 cm narrower, over the first 6 m of its far
    # approach inside the window (until its box's side is sampled); the rest of every drive is exact to its
    # 5 mm wander (the tracked near side's, measured on the simulator's trucks)
    def fill(model):
        rng = np.random.default_rng(11)
        s = np.arange(-60.0, 60.0, 2.0)
        for k in range(18):
            p = _lane(lambda u: np.zeros_like(u), (5.0, 8.5)[k % 2], s, rng, wander_m=0.005)
            if k % 3 == 0:
                p[(s >= -50.0) & (s < -44.0), 1] += 0.08
            t = k * 3.0 + s / SPEED_MPS
            for half in (s < -14.0, s > 14.0):
                model.add(p[half], t[half])

    def err_deg(model):
        fill(model)
        fit = model.fit(X, UP)
        return abs(np.degrees(np.arctan2(fit.tangent[1], fit.tangent[0])))

    kept = err_deg(RoadModel(trim_sigmas=np.inf, trim_floor_m=np.inf))
    assert kept > 0.002  # the cabs' ends tilt the straight (measured 0.0033-0.0037 deg over seeds)
    assert err_deg(RoadModel()) < 0.001  # (0.0001-0.0002)


def test_lanes_of_an_s_curve_keep_its_inflection_in_place():
    # two opposite 250 m bends of the road's centre line meeting at the station, lanes 5 and 8.5 m out
    # drawn as parallel curves 1.75 m either side of it (the inner lane of each bend the tighter: by κ² l),
    # nothing seen within 12 m. Without lbar s² beside the jump, and with a lane's mean offset (its sagitta
    # of opposite sign on the two sides) as its l̄, the jump moved 0.75 m to take up the lanes' curvatures
    # and the tangent ended 0.12 deg off
    rng = np.random.default_rng(2)
    model = RoadModel()
    _fill(model, lambda s: (np.minimum(s, 0.0) - np.maximum(s, 0.0)) / 250.0, rng, lanes=(-1.75, 1.75),
          blind_m=12.0, centre_m=6.75)
    fit = model.fit(_rotz(1.0) @ X, UP)
    assert abs(fit.s0) <= 0.5
    assert abs(np.degrees(np.arctan2(fit.tangent[1], fit.tangent[0]))) < 0.06  # heading(0) = 0 (0.04)


def test_a_lane_change_is_left_out_of_the_shape():
    rng = np.random.default_rng(3)
    model = RoadModel()
    _fill(model, lambda s: np.zeros_like(s), rng, n=12)
    s = np.arange(-60.0, -14.0, 2.5)
    p = _lane(lambda s: np.zeros_like(s), 5.0, s, rng)
    p[:, 1] += 3.5 * np.clip((s + 50.0) / 25.0, 0, 1)  # changes lane while approaching
    model.add(p, 100.0 + s / SPEED_MPS)
    fit = model.fit(X, UP)
    assert fit.rejected == 1
    assert np.degrees(np.arccos(fit.tangent @ X)) < 0.01


@pytest.mark.parametrize("drift_m, seed", [(0.8, 2), (0.6, 3)])
def test_trajectories_drifting_off_their_line_together_do_not_bend_the_shape(drift_m, seed):
    # eight vehicles on a 1500 m bend and four more that drift out of their line past the station: all in,
    # the shape bends their way (0.05-0.06 deg, every trajectory within four times the better quarter's
    # misfit, which the pull inflated); without them the others fit 1.5 times better and they misfit that
    # fit beyond the limit
    rng = np.random.default_rng(seed)
    model = RoadModel()
    _fill(model, lambda s: s / 1500.0, rng, n=8)
    s = np.arange(16.0, 60.0, 2.0)
    for k in range(4):
        p = _lane(lambda u: u / 1500.0, (5.0, 8.5)[k % 2], s, rng)
        p[:, 1] += drift_m * ((s - 16.0) / 44.0) ** 2
        model.add(p, 200.0 + 5.0 * k + s / SPEED_MPS)
    fit = model.fit(X, UP)
    assert fit.rejected == 4
    assert abs(np.degrees(np.arctan2(fit.tangent[1], fit.tangent[0]))) < 0.01  # (0.003 deg)


def test_too_few_trajectories_give_no_fit():
    model = RoadModel()
    rng = np.random.default_rng(4)
    s = np.arange(-60.0, -14.0, 2.5)
    for k in range(2):
        model.add(_lane(lambda s: np.zeros_like(s), 5.0, s, rng), 3.0 * k + s / SPEED_MPS)
    assert model.fit(X, UP) is None


def test_a_near_field_no_trajectory_reaches_widens_the_window_on_a_straight_road():
    """No trajectory reaches into the 50 m window: on a straight road the fit reaches twice as far, and its
    tangent is the road's; three drives on the approach to a 100 m bend fit no line as tightly as a
    trajectory must (it misses them by 0.95 m), and twelve on both sides of a 400 m bend take shape terms:
    no fit, rather than a line's tangent or a shape 100 m long. Drives seen only 52-95 m from the station:
    a VLP-16 8 m up sees no roof within ~25 m, and its sparse beams break tracks."""
    rng = np.random.default_rng(6)

    def seen_beyond(heading, n, beyond=True):
        model = RoadModel()
        _fill(model, heading, rng, n=n, blind_m=52.0, mount_deg=7.0, reach_m=95.0, beyond=beyond)
        return model

    fit = seen_beyond(lambda s: np.zeros_like(s), 12).fit(_rotz(7.0) @ _rotz(1.0) @ X, UP)  # started 1 deg off
    assert fit is not None and fit.window_m == 100.0
    assert np.degrees(np.arccos(np.clip(fit.tangent @ (_rotz(7.0) @ X), -1, 1))) < 0.01
    assert seen_beyond(lambda s: s / 100.0, 3, beyond=False).fit(_rotz(7.0) @ X, UP) is None
    assert seen_beyond(lambda s: s / 400.0, 12).fit(_rotz(7.0) @ X, UP) is None


def _straight_model(offsets, rng, lane_change_at=None):
    """A road model of straight drives along +X at `offsets` (their near sides, m left of the sensor), all
    through the station; lane_change_at: one more drive that moves 3.5 m left at s = 0."""
    s = np.arange(-60.0, 60.0, 2.5)
    model = RoadModel()
    for k, off in enumerate(offsets):
        model.add(_lane(lambda u: np.zeros_like(u), off, s, rng), 3.0 * k + s / SPEED_MPS)
    if lane_change_at is not None:
        p = _lane(lambda u: np.zeros_like(u), lane_change_at, s, rng)
        p[:, 1] += np.where(s > 0.0, 3.5, 0.0)
        model.add(p, 3.0 * len(offsets) + s / SPEED_MPS)
    return model, model.fit(X, UP)


def test_the_reference_lane_is_where_drives_share_the_nearest_lane():
    # the reference lane's centre lies half a car's width (0.9 m) beyond its drives' near side, 5 m out;
    # drivers keep their own line within 0.15 m (`_lane`): the nearest of a lane's drives sets it, within 3 sigma
    rng = np.random.default_rng(5)
    model, fit = _straight_model([5.0, 8.5, 5.0, 12.0, 5.0], rng)  # three in the nearest lane
    assert model.reference_offset_m(fit) == pytest.approx(5.9, abs=0.45)
    # two in it among five drives that all follow the shape (sparse traffic): that lane too
    model, fit = _straight_model([5.0, 8.5, 12.0, 5.0, 15.5], rng)
    assert fit.rejected == 0
    assert model.reference_offset_m(fit) == pytest.approx(5.9, abs=0.45)
    # two among four, or beside a drive the shape left out (a lane change): no lane yet
    model, fit = _straight_model([5.0, 8.5, 12.0, 5.0], rng)
    assert model.reference_offset_m(fit) is None
    model, fit = _straight_model([5.0, 8.5, 12.0, 5.0, 15.5], rng, lane_change_at=8.5)
    assert fit.rejected == 1
    assert model.reference_offset_m(fit) is None


def test_bounded_state():
    model = RoadModel(max_tracks=10, points_per_track=8)
    rng = np.random.default_rng(5)
    _fill(model, lambda s: np.zeros_like(s), rng, n=20)
    assert len(model.tracks) == 10 and all(t.shape[0] <= 8 for t in model.tracks)


def test_halves_of_one_vehicle_are_joined_across_the_station_and_only_those():
    # two lanes 3.5 m apart, a vehicle every 1.5 s alternating lanes, halves seen for |s| > 14 m; the model's
    # frame 2 deg off (lateral positions drift 0.035 m per metre): the timing picks the partner, the
    # lateral check (mean of the two end slopes times the gap) keeps it in its lane
    rng = np.random.default_rng(7)
    s_full = np.arange(-70.0, 70.0, 2.5)
    tracks, vehicle = [], []
    for k in range(12):
        p = _lane(lambda s: s / 400.0, (5.0, 8.5)[k % 2], s_full, rng) @ _rotz(2.0).T
        t = 1.5 * k + s_full / SPEED_MPS
        for half in (s_full < -14.0, s_full > 14.0):
            tracks.append((p[half] @ X, p[half] @ np.array([0.0, 1.0, 0.0]), t[half]))
            vehicle.append(k)
    groups = _join_across_station(tracks)
    assert sorted(len(g) for g in groups) == [2] * 12
    assert all(vehicle[g[0]] == vehicle[g[1]] for g in groups)


def test_road_surface_normal_at_the_reference_lane_of_a_twisted_crest_beside_a_verge_step():
    # carriageway 3..12 m left of the sensor, 6 m below: cross slope 2 % + 0.02 %/m along the road (a banking
    # run-in), a crest (-1e-4 /m curvature along the road), and the terrain beyond the road edges 8 cm
    # lower. The normal at the reference lane (4 m left, at the station) is the gradient's there.
    rng = np.random.default_rng(6)
    cross, twist, bend = 0.02, 0.0002, -1e-4

    def height(x, y):
        return -6.0 + cross * y + twist * x * y + 0.5 * bend * x * x

    xy = np.column_stack([rng.uniform(-40, 40, 8000), rng.uniform(-20, 30, 8000)])
    z = height(xy[:, 0], xy[:, 1]) - np.where((xy[:, 1] < 2.0) | (xy[:, 1] > 13.0), 0.08, 0.0)
    pts = np.column_stack([xy, z + rng.normal(0, 0.01, xy.shape[0])])
    surface = RoadSurface(seed=0)
    straight = RoadFit(X, 0.0, 3, 0, 0.0, X, np.array([0.0, 1.0, 0.0]), np.zeros(12), 0.0, 50.0)
    for chunk in np.array_split(pts, 8):
        surface.add(chunk, straight, UP, 6.0 - 4.0 * cross, (2.5, 12.5), 30.0)
    n_true = np.array([-(twist * 4.0), -cross, 1.0])  # gradient at x = 0, y = 4
    n_true /= np.linalg.norm(n_true)
    n = surface.normal_at(np.array([0.0, 4.0, -6.0]))
    assert np.degrees(np.arccos(n @ n_true)) < 0.005
    assert n @ UP > 0
    # a plane through the same points (what CorridorPlane reported) misses the twist at the lane by
    # atan(0.0002 · 7.5 m) = 0.086 deg: the test would see it
    assert np.degrees(np.arctan(twist * 7.5)) > 0.05


def _runoff_surface(ring_m: tuple[float, float], starts_m: float | None, rng, n=12000):
    """A carriageway 4..9 m left of a sensor 6 m above it whose cross slope is 6 % (a banked bend) up to
    starts_m along the road and then runs off at 0.1 %/m (a 60 m run-off of 6 %), turning about the road's
    line 2 m beyond the carriageway; ground seen only at ring_m[0] <= |s| <= ring_m[1] on both sides (the
    blind zone under the pole). Returns the points and the cross slope q(s) (a function of s, m)."""
    def q(s):
        return -0.06 + (0.0 if starts_m is None else 0.001 * np.maximum(s - starts_m, 0.0))

    s = rng.uniform(ring_m[0], ring_m[1], n) * rng.choice([-1.0, 1.0], n)
    l = rng.uniform(4.0, 9.0, n)
    z = -6.0 + q(s) * (l - 11.0)
    return np.column_stack([s, l, z + rng.normal(0.0, 0.01, n)]), q


def _surface_roll_err_deg(pts: np.ndarray, q0: float, d: float = 5.7) -> tuple[float, float]:
    """The surface's roll error at the reference lane (6 m left, at the station), degrees, and its own
    1-sigma there (d: the ground plane's offset, the band within its 0.3 m)."""
    surface = RoadSurface(seed=0)
    straight = RoadFit(X, 0.0, 3, 0, 0.0, X, np.array([0.0, 1.0, 0.0]), np.zeros(12), 0.0, 50.0)
    for chunk in np.array_split(pts, 12):
        surface.add(chunk, straight, UP, d, (4.0, 9.0), 30.0)
    p = np.array([0.0, 6.0, -6.0])
    n = surface.normal_at(p)
    return float(np.degrees(np.arctan2(n[1], n[2]) - np.arctan(-q0))), surface.normal_sigma_deg(p)


@pytest.mark.parametrize("starts_m", [-11.0, 0.0, 7.0, None])
def test_road_surface_cross_slope_where_a_runoff_starts_in_the_blind_zone_is_its_own_sides_line(starts_m):
    # ground 20-30 m before and after the station (an OS1-64 on a 6 m pole): a run-off starting in the blind
    # zone leaves the cross slope constant on one side and linear on the other. The two lines meet at the
    # run-off's start, and the station lies on one side of it: its cross slope is that side's line, exactly
    # (within the surface's own 3 sigma: 0.045° where the sloped side's line is carried 20 m to the station,
    # 0.005° on the constant side). A cubic through both sides (a Hermite interpolant between the windows'
    # middles, s = ±25 m: q(0) = (q₋ + q₊)/2 + 50 m (q₋' - q₊')/8) read 0.04°, 0.36° and 0.16° off
    rng = np.random.default_rng(7)
    pts, q = _runoff_surface((20.0, 30.0), starts_m, rng)
    q0, q_minus, q_plus = (float(q(np.array(s))) for s in (0.0, -25.0, 25.0))
    slope_minus, slope_plus = (float(q(np.array(s + 0.5)) - q(np.array(s - 0.5))) for s in (-25.0, 25.0))
    hermite_err_deg = np.degrees((q_minus + q_plus) / 2 + 50.0 * (slope_minus - slope_plus) / 8 - q0)
    err, sigma = _surface_roll_err_deg(pts, q0)
    assert abs(err) <= 3.0 * sigma, (err, sigma)
    if starts_m is not None and starts_m >= 0.0:
        assert abs(err) < abs(hermite_err_deg) / 4, (err, hermite_err_deg)


def test_a_crest_seen_in_rings_is_no_runoff():
    # ground in rings 20-30 m from a 6 m pole (s² + l² = r² on each: l and s² go together) over a 100 m
    # crest (-8 %/100 m) with no cross slope: each side's cross-slope line must share the crest's curvature,
    # or the curvature leaks into them (0.27° on the 100 m crest of the `vertical` plan) and they seem to
    # meet in the blind zone
    rng = np.random.default_rng(3)
    r = rng.choice(np.arange(20.0, 30.5, 0.7), 12000)
    l = rng.uniform(4.0, 9.0, r.size)
    s = np.sqrt(r**2 - l**2) * rng.choice([-1.0, 1.0], r.size)
    z = -6.0 - 0.5 * 8e-4 * s**2
    pts = np.column_stack([s, l, z + rng.normal(0.0, 0.01, r.size)])
    err, sigma = _surface_roll_err_deg(pts, 0.0, d=6.25)
    assert abs(err) < 3.0 * sigma, (err, sigma)


@pytest.mark.parametrize("ring", [True, False])
def test_a_side_seen_in_one_ring_does_not_separate_its_grade_from_its_cross_slope(ring):
    # the one beam of a Pandar64 on a 12 m pole that meets the road within 30 m (-25 deg: r = 23 m, 3 cm
    # range noise) draws one ring, s = sqrt(r² - l²): a grade is a function of l there, and the side's own
    # line (`_knot_side`) would trade the two; ground 15-30 m along the road separates them
    rng = np.random.default_rng(5)
    n = 6000
    l = rng.uniform(4.0, 9.0, n)
    r = 23.0 + rng.normal(0.0, 0.03, n)
    s = np.sqrt(r**2 - l**2) if ring else rng.uniform(15.0, 30.0, n)
    pts = np.column_stack([np.concatenate([-s, s]), np.concatenate([l, l]),
                           -12.0 + 0.01 * rng.normal(size=2 * n)])
    surface = RoadSurface(seed=0)
    straight = RoadFit(X, 0.0, 3, 0, 0.0, X, np.array([0.0, 1.0, 0.0]), np.zeros(12), 0.0, 50.0)
    surface.add(pts, straight, UP, 12.0, (4.0, 9.0), 30.0)
    assert surface.ready
    assert surface._side_separable(0) == surface._side_separable(1) == (not ring)


def test_road_surface_keeps_a_plane_where_the_ground_is_one_ring():
    # a 12 m pole sees the ground in one ring (|s| 22.5-23.5 m), where s² and the cubic terms are near
    # constants that trade with the cross slope: a constant 6 % cross slope is read within 3 sigma, no term
    # entering on the ring's noise
    rng = np.random.default_rng(8)
    pts, q = _runoff_surface((22.5, 23.5), None, rng)
    err, sigma = _surface_roll_err_deg(pts, float(q(np.array(0.0))))
    assert abs(err) < 3.0 * sigma


def test_a_term_across_the_road_enters_only_beside_its_own():
    # drives whose curvature grows with their offset (lanes 3 and 12 m out, 1/600 m at 7.5 m): lbar s² alone
    # explains them best (it entered alone before), but a lane's curvature is the road's changed by its
    # offset, so s² must be in too
    rng = np.random.default_rng(4)
    model = RoadModel()
    s = np.arange(-60.0, 60.0, 2.5)
    for k in range(16):
        off = (3.0, 12.0)[k % 2]
        p = _lane(lambda u, off=off: u * off / (7.5 * 600.0), off, s, rng)
        for half in (s < -14.0, s > 14.0):
            model.add(p[half], k * 3.0 + s[half] / SPEED_MPS)
    fit = model.fit(X, UP)
    for across in _ACROSS:
        assert across not in fit.columns or across - 1 in fit.columns, fit.columns
    assert {1, 3, 8, 10} & set(fit.columns)  # the road bends (s², or curvatures about s0)


@pytest.mark.parametrize("kappa", [(0.0, 0.0, 0.0, 0.0), (1 / 150.0, -1 / 220.0, 0.03, 7.0), (-1 / 90.0, 0.0, -0.05, 0.0)])
@pytest.mark.parametrize("s0", [-7.0, 0.0, 4.5])
def test_the_basis_slopes_are_the_basis_derivatives(s0, kappa):
    # heading() and the tangent at the station use the analytic slopes: they must be d/ds of the columns,
    # parabolas or arcs (curvatures before and after s0, the road's slope there)
    s = np.array([-30.0, -5.0, 0.0, 3.0, 12.0, 40.0])
    lbar = np.full(s.size, 6.5)
    h = 1e-5
    numeric = (_design(s + h, lbar, s0, kappa) - _design(s - h, lbar, s0, kappa)) / (2 * h)
    assert np.allclose(_design_slope(s, lbar, s0, kappa), numeric, atol=1e-4)
    assert np.allclose(_slope_row(6.5, s0, kappa), _design_slope(np.zeros(1), np.full(1, 6.5), s0, kappa)[0])


@pytest.mark.parametrize("k", [1 / 150.0, -1 / 80.0])
@pytest.mark.parametrize("tilt", [0.0, 0.04, -0.03])
def test_arc_columns_are_circles_tangent_to_the_road_at_the_jump(k, tilt):
    # a circle of curvature k leaving u = 0 at the angle tilt to x: its offset from that tangent line u
    # metres along x is k / 2 times the column, to the micrometre 60 m round it; u² where k = 0
    sig = np.linspace(0.0, 60.0, 61)  # arc length
    x = (np.sin(tilt + k * sig) - np.sin(tilt)) / k
    y = (np.cos(tilt) - np.cos(tilt + k * sig)) / k
    np.testing.assert_allclose(0.5 * k * _arc(x, k, tilt), y - x * np.tan(tilt), atol=1e-6)
    np.testing.assert_allclose(_arc(x, 0.0, 0.0), x * x, rtol=1e-12)


@pytest.mark.parametrize("radius_m, s0_m", [(200.0, 6.0), (-200.0, 6.0), (200.0, -6.0), (-200.0, -6.0)])
def test_a_bend_seen_on_one_side_of_the_station_is_extrapolated_on_its_circle(radius_m, s0_m):
    # the station 6 m inside a 200 m bend that ends (s0 > 0, an exit) or starts (s0 < 0, an entry) 6 m
    # past it, nothing seen within 20 m: the tangent is the arc's, carried 26 m past its data. A parabola
    # through the arc's positions turns 0.22-0.39° from the circle's tangent there (these data, over
    # seeds); the circle tangent to the straight's direction at s0 misses by its noise (5 mm wander:
    # 0.001-0.04° over seeds 1-5)
    rng = np.random.default_rng(1)
    model = RoadModel()
    R = radius_m
    if s0_m > 0:  # the bend until s0, then straight; heading 0 at the station
        heading = lambda s: np.minimum(s, s0_m) / R
    else:  # straight until s0, then the bend
        heading = lambda s: np.maximum(s, s0_m) / R
    _fill(model, heading, rng, n=20, blind_m=20.0, mount_deg=3.0, wander_m=0.005)
    fit = model.fit(_rotz(3.5) @ X, UP)
    err = np.degrees(np.arctan2(fit.tangent[1], fit.tangent[0])) - 3.0
    assert abs(err) < 0.05
    assert fit.s0 == pytest.approx(s0_m, abs=0.3)


@pytest.mark.parametrize("radius_m", [200.0, -200.0])
def test_a_vehicles_halves_across_a_bends_exit_are_joined_on_the_fitted_shape(radius_m):
    # the station 6 m inside a 200 m bend that ends 6 m past it, nothing seen within 20 m: across the 40 m
    # gap a vehicle moves sideways by (0.13 rad / 2) * 14 m = 0.9 m more than the mean of its halves' end
    # slopes says, and that rule joins none of them (40 trajectories); against the fitted exit the halves'
    # offsets agree within their 5 mm wander, and all 20 vehicles are joined. Each then pins the place of
    # the bend's end with its one offset: the tangent is within 0.004-0.0065° (0.012-0.014° with the
    # halves apart), its sigma 0.002°
    rng = np.random.default_rng(1)
    model = RoadModel()
    _fill(model, lambda s: np.minimum(s, 6.0) / radius_m, rng, n=20, blind_m=20.0, mount_deg=3.0,
          wander_m=0.005)
    tracks = [(s, l, t) for s, l, t in model._frame_coords(_rotz(3.0) @ X, UP)[0]]
    assert all(len(g) == 1 for g in _join_across_station(tracks))
    fit = model.fit(_rotz(3.5) @ X, UP)
    assert fit.tracks == 20 and fit.rejected == 0
    err = np.degrees(np.arctan2(fit.tangent[1], fit.tangent[0])) - 3.0
    assert abs(err) < 0.008
    assert fit.s0 == pytest.approx(6.0, abs=0.05)


@pytest.mark.parametrize("radius_m", [300.0, -300.0])
def test_a_banked_bends_cross_slope_is_read_across_its_lanes_curves(radius_m):
    # a 6 % bank on a 300 m bend: the height is the cross slope times the distance across the lanes' curves
    # (normal to them), and ground is seen 15-30 m either side of the station, 4-11 m out. Along l that
    # distance is longer by l κ² s² / 2 (5.5 cm 30 m out and 11 m across), which the plane's terms read as a
    # cross slope 0.3 % shallow: 0.009° at the reference lane. 5 mm of height noise on 24,000 points leaves
    # the cross slope a sigma of 1.6e-5 (0.0009°); the shape's parabola standing in for the circle 0.0005°
    rng = np.random.default_rng(3)
    q, kappa, n = 0.06, 1.0 / radius_m, 24000
    s = rng.uniform(15.0, 30.0, n) * rng.choice([-1.0, 1.0], n)
    l = rng.uniform(4.0, 11.0, n)
    across = np.sign(kappa) * (1.0 / abs(kappa) - np.hypot(s, 1.0 / abs(kappa) - np.sign(kappa) * l))
    pts = np.column_stack([s, l, -6.0 + q * across + rng.normal(0.0, 0.005, n)])
    coef = np.zeros(12)
    coef[1] = 0.5 * kappa  # the shape through the sensor's foot: l = κ s² / 2 (its heading turns by κ s)
    bend = RoadFit(X, 0.0, 3, 0, 0.0, X, np.array([0.0, 1.0, 0.0]), coef, 0.0, 50.0, (0, 1))
    surface = RoadSurface(seed=0)
    for chunk in np.array_split(pts, 12):
        surface.add(chunk, bend, UP, 6.0 - 7.0 * q, (-1.0, 12.0), 30.0)
    n_true = np.array([0.0, -q, 1.0]) / np.hypot(q, 1.0)  # the gradient at the station, 6 m out
    n = surface.normal_at(np.array([0.0, 6.0, -6.0]))
    err_deg = np.degrees(np.arctan2(np.linalg.norm(np.cross(n, n_true)), n @ n_true))
    assert err_deg < 0.0005 + 3 * 0.0009
