"""Both calibrators on the same simulated scans, one road family each: final errors pinned (deterministic:
same scenario and seed, same scans). The tolerance is a quarter of the 0.015 deg that a mis-reported yaw
would add, so a calibrator whose rotation drifts by that much fails. A change that moves a pin must say
why in its commit and update it (measured with `python -m pytest tests/test_calibrators.py`)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from calib_sim import plan_cell, shared_run

from sim.config import load_scenario, with_overrides
from tools.cli import catalogue_dir

TOL_DEG = 0.004
FAMILIES = {  # name: (catalogue scenario, overrides, {calibrator: (final err_deg, final yaw error deg)})
    "arc": ("arc", {"duration_s": 40.0}, {"wen2023": (0.24118, -0.24118), "centreline": (0.00669, 0.0066)}),
    "arc_inside": ("arc", {"duration_s": 40.0, "mount.offset_m": -13.0},
                   {"wen2023": (0.77585, 0.77585), "centreline": (0.00721, 0.0067)}),
    "s_curve": ("s_curve", {"duration_s": 40.0}, {"wen2023": (16.05903, 16.05903), "centreline": (0.09924, -0.09919)}),
    "two_way": ("two_way", {"duration_s": 30.0}, {"wen2023": (0.06769, 0.06769), "centreline": (0.00241, -0.00241)}),
    # an 8 % crest on a 100 m vertical curve centred on the station (the vertical plan's worst cell for a
    # plane through the window's ground: a parabola's mean slope is not its slope at the station)
    "crest": ("grade", {"duration_s": 30.0, "road.grade_pct": 4.0, "road.grade_end_pct": -4.0,
                        "road.vertical_curve_m": 100.0, "road.vertical_curve_offset_m": 0.0},
              {"wen2023": (0.53157, 0.01169), "centreline": (0.0044, 0.00322)}),
    # a 6 % banked bend, mount 80 m into it (the 60 m run-in, centred on the bend's start, ends 50 m before
    # the station; the pin keeps its old name; 0.026 -> 0.019 once the surface's cross slope was read across
    # the lanes' curves, not along l)
    "banking_run_in": ("banked_curve", {"duration_s": 30.0, "road.lanes": 2, "road.crossfall_pct": 0.0,
                                        "mount.station_m": 80.0},
                       {"wen2023": (3.81614, -1.78658), "centreline": (0.01877, 0.01384)}),
    # the same bend's exit, mount 19 m before the bend ends: its run-off starts 11 m before the station, in
    # the blind zone (constant bank on one side, linear on the other; one twist through both left the tilt
    # 0.37 deg off, a cubic cross slope 0.12, the sloped side's own line 0.05: the final error less its yaw;
    # yaw 0.035 -> 0.043 with the exit's one-sided curvature preferred to global terms: its last refit)
    "banking_run_off": ("banked_curve", {"duration_s": 30.0, "road.lanes": 2, "road.crossfall_pct": 0.0,
                                         "mount.station_m": 300.0},
                        {"wen2023": (3.49136, 2.07336), "centreline": (0.0568, 0.04254)}),
    # a T junction whose first fitted vehicles are crossing traffic: the bootstrap must end on the road the
    # sensor stands beside, not the crossing one 90 deg away (0.028 -> 0.012 once the nearest movement was
    # read from every moving straight track, the approach's short pieces too, and the crossing road's
    # drives farther out were no longer averaged in: converged after 7 vehicles, not 15; 0.01241 -> 0.01147
    # once the crossing road's drives fitted before no longer counted against the road beside the sensor)
    "tee": ("tee", {}, {"wen2023": (33.5827, 33.5827), "centreline": (0.02033, 0.01744)}),
    "yaw40": ("straight", {"duration_s": 30.0, "mount.yaw_deg": 40.0, "mount.pitch_deg": 10.0, "mount.roll_deg": -6.0},
              {"wen2023": (0.20535, 0.03636), "centreline": (0.00314, 0.00265)}),
}


@pytest.mark.parametrize("family", list(FAMILIES))
def test_final_errors_of_both_calibrators_are_pinned(family):
    base, overrides, pins = FAMILIES[family]
    scenario = with_overrides(load_scenario(catalogue_dir() / f"{base}.toml"), **{"output.rrd": False, **overrides})
    result = shared_run(scenario, tuple(pins))
    for name, (err, yaw_err) in pins.items():
        r = result[name]
        assert r["ready"], name
        assert r["err_deg"] == pytest.approx(err, abs=TOL_DEG), name
        assert r["yaw_err_deg"] == pytest.approx(yaw_err, abs=TOL_DEG), name  # a 0.015 deg yaw bias fails here
        assert np.isfinite(r["unc_deg"]) and r["unc_deg"] > 0
    # where the paper names its limit (bends, the mount at an S-curve's inflection, vertical curves, a
    # twisting surface) the default holds
    if family in ("arc", "arc_inside", "s_curve", "crest", "banking_run_in", "banking_run_off", "tee"):
        assert result["centreline"]["err_deg"] < 0.5 * result["wen2023"]["err_deg"]


def test_drives_that_look_straight_over_a_bend_do_not_restart_the_bootstrap():
    # the curves plan's 200 m bend, the mount outside it at the apex: drives seen on one side of it look
    # straight (chords, 21-24 deg off the station's tangent) and agree; they are the bend, not another
    # road, while the road model holds its curved trajectories. They restarted the bootstrap 25 s in: the
    # run ended on 7 fitted vehicles, 0.65 deg off. The plan's pass is 0.1 deg
    r = shared_run(plan_cell("curves", {"road.kind": "arc", "road.radius_m": 200.0, "mount.station_m": 120.0,
                                        "mount.offset_m": 6.0}), ("centreline",))["centreline"]
    assert r["ready"] and r["vehicles"] >= 20 and r["err_deg"] <= 0.1, r


def test_a_vehicle_turned_against_x_on_a_bend_is_measured_across_its_own_heading():
    # the curves plan's 200 m bend, the mount inside it at the apex: a vehicle 45 m along is turned by
    # 45/200 rad against X, and across X its near corner sticks out of its side by that times half its
    # length (~0.5 m); the lanes' shapes bent with it and the tangent ended 0.196 deg off. Across the road
    # model's heading the issue's 0.05 deg holds
    r = shared_run(plan_cell("curves", {"road.kind": "arc", "road.radius_m": 200.0, "mount.station_m": 120.0,
                                        "mount.offset_m": -10.0}), ("centreline",))["centreline"]
    assert r["ready"] and r["err_deg"] <= 0.05, r


def test_straight_drives_past_a_bend_exit_are_no_mount_change():
    # the crossfall plan's 300 m bend with 2.5 % crossfall and 6 % superelevation, one way, the mount 19 m
    # before the bend ends: every straight drive misses the station's tangent by the exit's turn, from the
    # first one on. Four of them agreeing were taken for a turned sensor before the road model was trusted:
    # the restart left 5 fitted vehicles and 4.4 deg. A knock turns only the drives after it
    exit_turn_deg = math.degrees(19.0 / 300.0)
    sc = plan_cell("crossfall", {"road.crossfall_pct": 2.5, "road.superelevation_pct": 6.0,
                                 "road.bidirectional": False, "mount.station_m": 300.0})
    r = shared_run(sc, ("centreline",))["centreline"]
    assert r["ready"] and r["vehicles"] >= 10 and r["err_deg"] < 0.1 * exit_turn_deg, r


def test_a_bend_exit_20_m_out_stays_a_bend_that_ends_there():
    # the crossfall plan's 300 m bend with 2.5 % crossfall, one way, the mount 19 m before the bend ends
    # (seed 2): judged at the station before it was placed, the exit looked less like a curvature ending
    # 20 m out than like one everywhere, and refits took s² with s³ and s⁴ beside it, 0.19° off on 1-2 cm
    # residuals, 42 vehicles in. The plan's pass: within 0.1° from the 20th vehicle on
    sc = plan_cell("crossfall", {"road.crossfall_pct": 2.5, "road.superelevation_pct": 0.0,
                                 "road.bidirectional": False, "mount.station_m": 300.0}, seed_index=1)
    r = shared_run(sc, ("centreline",))["centreline"]
    assert r["ready"] and r["worst_settled_deg"] <= 0.1, r


def test_heavy_rain_shortens_every_track_and_the_road_is_still_found():
    # 10 mm/h: extinction 0.01 * 10^0.6 = 0.040 /m, so an OS1-64's returns end at ~32 m (L e^(alpha L) =
    # its clear-air reach); below ~14 m its lowest beam misses the vehicles' sides, and every track spans
    # 8-10 m, short of min_track_span_m = 20: in 40 s the faults plan's rain cell fitted no vehicle. Spans
    # judged against what the longest recent tracks span, the same vehicles give the issue's 0.05 deg
    scenario = with_overrides(load_scenario(catalogue_dir() / "straight.toml"), seed=1, duration_s=40.0,
                              **{"sensor.rain_rate_mm_h": 10.0, "output.rrd": False})
    r = shared_run(scenario, ("centreline",))["centreline"]
    assert r["ready"] and r["vehicles"] >= 5 and r["err_deg"] <= 0.05, r


def test_the_span_a_track_needs_follows_the_sensors_reach_only_below_the_parameter():
    from calib.centreline import SPAN_SHARE, SPAN_TRACKS, Centreline

    cal = Centreline()
    assert cal._min_span_m() == 20.0  # no track seen yet: the parameter
    cal._spans.extend([60.0] * SPAN_TRACKS + [12.0] * 8)  # clear air, many tracks cut short by the view
    assert cal._min_span_m() == 20.0
    cal._spans.extend([9.0] * 30)  # rain: every track spans 9 m
    assert cal._min_span_m() == pytest.approx(SPAN_SHARE * 9.0)


def test_a_high_pole_that_sees_the_road_in_about_one_ring_keeps_its_tilt():
    # a Pandar64 (lowest beam -25 deg) on a 12 m pole over a 5 % grade sees the carriageway only 21-30 m out
    # on either side, near one ring, where s² + l² = r² ties a grade to a cross slope: each side's own
    # cross-slope line (calib.roadsurface's run-off rule) came out 36 deg across before such sides were
    # left to the surface's single fit
    r = shared_run(plan_cell("sensors", {"sensor.model": "hesai-pandar64", "mount.height_m": 12.0}),
                   ("centreline",))["centreline"]
    assert r["ready"] and r["err_deg"] <= 0.05, r


def test_a_hires_vlp16_12_m_up_finds_its_road_plane_beyond_the_ground_range():
    # its lowest beam (-10 deg) meets the ground 68 m out, beyond ground_max_range_m = 60 m: before its road
    # plane was taken from the nearest ground, however far, the sensors plan's cell fitted no vehicle
    r = shared_run(plan_cell("sensors", {"sensor.model": "velodyne-vlp16-hires", "mount.height_m": 12.0}),
                   ("centreline",), settled_after_vehicles=10)["centreline"]
    assert r["ready"] and r["vehicles"] >= 15 and r["err_deg"] <= 0.05 and r["worst_settled_deg"] <= 0.1, r


@pytest.mark.parametrize(("height_m", "offset_m", "sign"), [(15.0, -22.0, 1.0), (3.0, 25.0, -1.0)])
def test_the_issues_mount_envelope_holds_on_a_straight_road(height_m, offset_m, sign):
    # the mounts plan's corners of issue 8's envelope: a 15 m pole across the road (the reference lane the
    # farthest) and a 3 m pole 25 m out, mis-mounted by roll 10, pitch 15, yaw 60 deg either way
    angles = {"mount.roll_deg": 10.0 * sign, "mount.pitch_deg": 15.0 * sign, "mount.yaw_deg": 60.0 * sign}
    r = shared_run(plan_cell("mounts", {"mount.height_m": height_m, "mount.offset_m": offset_m, **angles}),
                   ("centreline",))["centreline"]
    assert r["ready"] and r["err_deg"] <= 0.05, r
