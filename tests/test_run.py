"""End to end: real SUMO, real netconvert, real Embree scans, the real calibrator, real rerun files.

Runs are short (tens of simulated seconds) but long enough for vehicles to pass the mount and be fitted.
"""

import csv
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from sim.config import load_scenario, to_toml, with_overrides
from sim.frames import R_from_rpy_deg, geodesic_deg
from sim.loop.record import BLUEPRINT_ENTITIES, read_recording
from sim.loop.run import run_scenario, with_native_sensor
from tools.cli import catalogue_dir, main
from tools.report import PAPER_YAW_DEG, read_metrics

CATALOGUE = sorted(catalogue_dir().glob("*.toml"))


def _short(name: str, **overrides):
    return with_overrides(load_scenario(catalogue_dir() / f"{name}.toml"), **overrides)


# The paper's method on every catalogue scenario after 10 simulated seconds: (err_deg, vehicles_fitted) of
# the last frame, None before an estimate. Deterministic (same scenario + seed, byte-identical metrics),
# measured with the code of the commit that last moved them; the band is well inside the 0.015 deg a
# mis-reported rotation would add. A change that moves a value says why and updates it here.
CATALOGUE_PINS_WEN2023_10S = {
    "arc": (11.1428, 3), "banked_curve": (3.7518, 9), "bremen_highway": (0.0223, 12), "bump": (0.0768, 7),
    "crest": (0.2223, 5), "crown": (1.4343, 6), "grade": (0.2289, 7), "junction": (44.2407, 8),
    "paper_table": (0.0544, 5), "ramp": (5.0684, 15), "s_curve": (16.4827, 8), "sag": (0.1105, 5),
    "straight": (0.1625, 5), "tee": (71.4817, 4), "two_way": (0.1341, 6),
}
PIN_TOL_DEG = 0.002


@pytest.mark.parametrize("path", CATALOGUE, ids=lambda p: p.stem)
def test_every_catalogue_scenario_runs_and_its_final_error_is_pinned(path, tmp_path):
    scenario = with_overrides(load_scenario(path), duration_s=10.0,
                              **{"output.rrd": False, "calibrator.name": "wen2023"})
    result = run_scenario(scenario, tmp_path, progress=False)
    rows = read_metrics(tmp_path)
    assert len(rows) == result.frames == round(10.0 * with_native_sensor(scenario).sensor.rate_hz)
    assert result.summary["complete"] is True
    assert result.summary["max_vehicles_in_view"] >= 1
    for r in rows:  # the truth columns are the scenario's mount (no events in the first 10 s)
        assert (r["true_roll_deg"], r["true_pitch_deg"], r["true_yaw_deg"]) == pytest.approx(
            (scenario.mount.roll_deg, scenario.mount.pitch_deg, scenario.mount.yaw_deg), abs=1e-9)
    final = result.summary["final"]
    measured = None if final is None else (round(final["err_deg"], 4), result.summary["vehicles_fitted"])
    assert path.stem in CATALOGUE_PINS_WEN2023_10S, f"no pin for {path.stem}: measured {measured}"
    pin = CATALOGUE_PINS_WEN2023_10S[path.stem]
    if pin is None:
        assert final is None, measured
    else:
        assert measured is not None and final["err_deg"] == pytest.approx(pin[0], abs=PIN_TOL_DEG), measured
        assert result.summary["vehicles_fitted"] == pin[1], measured


@pytest.fixture(scope="module")
def paper_run(tmp_path_factory):
    """The paper's mount (4, 10, 6) on a straight road, long enough to fit ~40 vehicles, recorded; the
    calibrator named (not the default) so that a change of default does not move the pins below."""
    out = tmp_path_factory.mktemp("paper")
    scenario = _short("paper_table", duration_s=40.0,
                      **{"output.rrd_every_n_frames": 20, "calibrator.name": "centreline"})
    return scenario, run_scenario(scenario, out, progress=False)


# paper_run's final estimate and positioning, measured (deterministic); the angle band is far inside the
# 0.015 deg a mis-reported rotation adds (yaw moved 5.98823 -> 6.00101 when the near side's band began to
# narrow with the ray's across-road share on a straight road: the rear face no longer pulls it in far away;
# 6.00101 -> 6.00356 when the near side came to be measured across the road model's own heading: its
# generations then supersede the tracks of the bootstrap's coarser X, and the fit rests on fewer)
PAPER_RUN_EST_DEG = {"roll_deg": 4.00271, "pitch_deg": 9.99894, "yaw_deg": 6.00356}  # centreline's road model
PAPER_RUN_POSITIONING_M = {
    "calibrated": {"longitudinal_rmse_m": 0.01712, "lateral_rmse_m": 0.04846, "vertical_rmse_m": 0.00187},
    "uncalibrated": {"longitudinal_rmse_m": 1.5642, "lateral_rmse_m": 3.7854, "vertical_rmse_m": 6.7036},
}


def test_final_estimate_is_pinned(paper_run):
    _, result = paper_run
    final = result.summary["final"]
    assert final is not None and result.summary["vehicles_fitted"] == 43
    for key, pinned in PAPER_RUN_EST_DEG.items():
        assert final["est"][key] == pytest.approx(pinned, abs=0.002), key
    assert final["err_deg"] == pytest.approx(0.00422, abs=0.002)
    assert result.summary["converged_after_vehicles"] == 2


def test_three_cm_of_range_noise_on_a_straight_road_leaves_at_most_0_01_deg_from_30_vehicles_on(paper_run):
    """The paper's straight road with its 3 cm range noise (issue 8's target): from the 30th fitted vehicle
    on, every frame's estimate is within 0.01 deg."""
    _, result = paper_run
    late = [r["err_deg"] for r in read_metrics(result.out_dir) if r["vehicles_fitted"] >= 30]
    assert late and max(late) <= 0.01, max(late)


def test_positioning_rmse_is_pinned(paper_run):
    _, result = paper_run
    pos = result.summary["positioning"]
    assert pos["vehicle_observations"] == 600
    for key, pinned in PAPER_RUN_POSITIONING_M["calibrated"].items():
        assert pos["calibrated"][key] == pytest.approx(pinned, abs=0.002), key
    for key, pinned in PAPER_RUN_POSITIONING_M["uncalibrated"].items():
        assert pos["uncalibrated"][key] == pytest.approx(pinned, rel=0.01), key
    # physics: 10 deg of pitch over vehicles ~40 m out puts them metres off in height uncalibrated
    assert pos["uncalibrated"]["vertical_rmse_m"] > 40 * np.sin(np.radians(8.0))


def test_metrics_columns_read_back_consistent(paper_run):
    """est_*, true_*, err_deg and err_{roll,pitch,yaw}_deg as written (6 decimals): per-axis errors are
    est - true, err_deg is the geodesic angle between the two rotations, empty before the first estimate."""
    _, result = paper_run
    rows = read_metrics(result.out_dir)
    assert len(rows) == 400
    before = [r for r in rows if not r["ready"]]
    ready = [r for r in rows if r["ready"]]
    assert before and ready and rows.index(ready[0]) == len(before)  # not ready, then ready to the end
    for r in before:
        if r["est_yaw_deg"] is None:
            assert r["err_deg"] is None and r["err_yaw_deg"] is None
    for r in ready:
        for a in ("roll", "pitch", "yaw"):
            assert r[f"err_{a}_deg"] == pytest.approx(r[f"est_{a}_deg"] - r[f"true_{a}_deg"], abs=2e-6), a
        R_est = R_from_rpy_deg(r["est_roll_deg"], r["est_pitch_deg"], r["est_yaw_deg"])
        R_true = R_from_rpy_deg(r["true_roll_deg"], r["true_pitch_deg"], r["true_yaw_deg"])
        assert r["err_deg"] == pytest.approx(geodesic_deg(R_est, R_true), abs=1e-4)
    last = rows[-1]
    final = result.summary["final"]
    for a in ("roll", "pitch", "yaw"):
        assert last[f"est_{a}_deg"] == pytest.approx(final["est"][f"{a}_deg"], abs=1e-6)
    # converged_after_vehicles, recomputed from the rows: the fewest vehicles from which on err <= 0.1
    ok_to_end = [all(x["err_deg"] is not None and x["err_deg"] <= 0.1 for x in rows[j:]) for j in range(len(rows))]
    assert result.summary["converged_after_vehicles"] == rows[ok_to_end.index(True)]["vehicles_fitted"]


def test_summary_times_the_build_and_every_stage(paper_run):
    _, result = paper_run
    s = result.summary
    assert s["build_s"] > 0
    stages = s["stage_wall_s"]
    assert set(stages) == {"simulate", "scan", "wait for calibrator", "score", "record", "calibrate"}
    assert all(v >= 0 for v in stages.values()) and stages["scan"] > 0 and stages["calibrate"] > 0
    main_thread = sum(v for k, v in stages.items() if k != "calibrate")  # calibrate overlaps the others
    assert main_thread == pytest.approx(s["wall_s"], abs=0.0005 * len(stages))
    assert s["realtime_factor"] == pytest.approx(s["sim_duration_s"] / s["wall_s"], rel=1e-3)


def _points_per_row(path, entity: str) -> list[np.ndarray]:
    """Points3D positions logged to `entity` in a .rrd, one (k, 3) float32 array per logged row."""
    from rerun.chunk import RrdReader

    out = []
    for chunk in RrdReader(str(path)).store().stream():
        if chunk.entity_path == entity:
            column = chunk.to_record_batch().column("Points3D:positions")
            out += [np.asarray(row.values.flatten(), np.float32).reshape(-1, 3) for row in column]
    return out


def test_recording_holds_the_calibrators_diagnostics(paper_run):
    """The ground inliers the calibrator reports are logged (sensor frame, under the true pose) and lie on a
    plane parallel to the true road: mapped by the true mount they sit at the road (-height_m) or at the
    terrain beside it (KERB_DROP_M lower), not wherever an identity pose would put them."""
    from sim.world.road import KERB_DROP_M

    scenario, result = paper_run
    rrd = result.out_dir / "recording.rrd"
    entities, _ = read_recording(rrd)
    base = "/site/road/sensor_true/calib"
    logged = result.frames // 20
    for name in ("ground_inliers", "tracks", "trajectories"):
        assert 0 < entities[f"{base}/{name}"]["temporal"] <= logged, name
    inliers = _points_per_row(rrd, f"{base}/ground_inliers")
    assert len(inliers) == entities[f"{base}/ground_inliers"]["temporal"]
    m = scenario.mount
    R_true = R_from_rpy_deg(m.roll_deg, m.pitch_deg, m.yaw_deg)
    pts = np.concatenate(inliers).astype(np.float64)
    assert pts.shape[0] > 1000
    normal = np.linalg.svd(pts - pts.mean(axis=0), full_matrices=False)[2][-1]
    assert np.degrees(np.arccos(abs(normal @ R_true[2]))) < 0.05
    z_road = pts @ R_true[2]
    assert np.std(z_road) < 0.02  # measured 0.008: range noise about one plane
    # measured: -6.08, the shoulder (the dominant near-horizontal surface within ground_max_range_m)
    assert min(abs(z_road.mean() + m.height_m), abs(z_road.mean() + m.height_m + KERB_DROP_M)) < 0.01


def test_recording_holds_the_blueprint_entities(paper_run):
    _, result = paper_run
    entities, n_blueprints = read_recording(result.out_dir / "recording.rrd")
    assert n_blueprints == 1
    assert set(BLUEPRINT_ENTITIES) <= set(entities)
    assert entities["/site/vehicles"]["temporal"] == result.frames
    assert entities["/site/road/sensor_true/scan/by_class"]["temporal"] == result.frames // 20


def test_report_writes_png_and_the_paper_table(paper_run, capsys):
    _, result = paper_run
    assert main(["report", str(result.out_dir)]) == 0
    out = capsys.readouterr().out
    png = result.out_dir / "convergence.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000
    assert "vehicles |   roll_deg |  pitch_deg |    yaw_deg" in out
    assert f"{PAPER_YAW_DEG[0]:.6f}" in out  # the paper's column beside ours


def test_same_seed_gives_byte_identical_metrics(tmp_path):
    scenario = _short("straight", duration_s=12.0, **{"output.rrd": False})
    run_scenario(scenario, tmp_path / "a", progress=False)
    run_scenario(scenario, tmp_path / "b", progress=False)
    run_scenario(with_overrides(scenario, seed=scenario.seed + 1), tmp_path / "c", progress=False)
    a, b, c = ((tmp_path / d / "metrics.csv").read_bytes() for d in "abc")
    assert a == b
    assert a != c


def test_bump_changes_truth_at_its_time_and_the_estimate_follows(tmp_path, capsys):
    scenario = _short("bump", duration_s=70.0, **{"output.rrd": False})
    ev = scenario.events[0]
    result = run_scenario(scenario, tmp_path, progress=False)
    rows = read_metrics(tmp_path)
    before = [r for r in rows if r["sim_time_s"] < ev.at_s]
    after = [r for r in rows if r["sim_time_s"] >= ev.at_s]
    m = scenario.mount
    assert before[-1]["true_yaw_deg"] == pytest.approx(m.yaw_deg)
    assert after[0]["true_yaw_deg"] == pytest.approx(m.yaw_deg + ev.dyaw_deg)
    assert after[0]["true_pitch_deg"] == pytest.approx(m.pitch_deg + ev.dpitch_deg)
    assert after[0]["true_roll_deg"] == pytest.approx(m.roll_deg + ev.droll_deg)
    # at the bump the old estimate is off by about the bump's rotation; then it re-converges on the new mount
    bump_deg = geodesic_deg(R_from_rpy_deg(m.roll_deg, m.pitch_deg, m.yaw_deg),
                            R_from_rpy_deg(m.roll_deg + ev.droll_deg, m.pitch_deg + ev.dpitch_deg, m.yaw_deg + ev.dyaw_deg))
    assert after[0]["err_deg"] == pytest.approx(bump_deg, abs=0.1)
    response = result.summary["events"][0]["response"]
    assert response["reconverged_after_vehicles"] is not None and response["reconverged_after_vehicles"] <= 20
    assert rows[-1]["err_deg"] <= 0.1
    assert result.summary["final"]["err_deg"] == pytest.approx(rows[-1]["err_deg"], abs=1e-6)
    # the response's figures come from the rows: the error just before and at the bump, the peak after it
    assert response["err_before_deg"] == pytest.approx(before[-1]["err_deg"], abs=1e-6)
    assert response["err_at_deg"] == pytest.approx(after[0]["err_deg"], abs=1e-6)
    assert response["peak_err_deg"] == pytest.approx(max(r["err_deg"] for r in after if r["err_deg"] is not None),
                                                     abs=1e-6)
    # the report and the sweep table say so in words
    assert main(["report", str(tmp_path)]) == 0
    text = capsys.readouterr().out
    n = response["reconverged_after_vehicles"]
    assert (f"bump at {ev.at_s:g} s (d roll {ev.droll_deg:g}, d pitch {ev.dpitch_deg:g}, d yaw {ev.dyaw_deg:g} "
            f"deg): err before {response['err_before_deg']:.4f} deg, at {response['err_at_deg']:.4f} deg, peak "
            f"{response['peak_err_deg']:.4f} deg; re-converged (<= 0.1 deg for good) after {n} vehicles "
            f"({response['reconverged_after_s']:.1f} s)") in text
    from tools.sweep import table_row

    row = table_row(result.summary)
    assert row.startswith(f"| bump (bump at {ev.at_s:g} s: re-converged after {n} vehicles) | "
                          f"{result.summary['vehicles_fitted']} | {rows[-1]['err_deg']:.3f} | ")


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["ctrl-c", "sigterm"])
def test_interrupt_flushes_parsable_metrics_and_incomplete_summary(tmp_path, signum, capsys):
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "tools.cli", "run", str(catalogue_dir() / "straight.toml"),
                             "--out", str(out), "--duration", "600"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, env={**os.environ, "MPLBACKEND": "Agg"})
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline:  # wait until frames are being written
        metrics = out / "metrics.csv"
        if metrics.is_file() and metrics.read_text().count("\n") > 21:  # header + 21 rows
            break
        time.sleep(0.2)
    proc.send_signal(signum)
    assert proc.wait(timeout=60) == 130
    summary = json.loads((out / "summary.json").read_text())
    assert summary["complete"] is False
    with open(out / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == summary["frames"] > 20
    entities, _ = read_recording(out / "recording.rrd")
    assert entities["/site/vehicles"]["temporal"] == summary["frames"]
    # the closing table and the report flag the run as interrupted
    first = proc.stdout.read().decode().splitlines()[0]
    assert first.startswith(f"straight: {summary['frames']} frames") and first.endswith("[INTERRUPTED]")
    if signum == signal.SIGINT:
        assert main(["report", str(out)]) == 0
        assert f"run straight: {summary['frames']} frames" in (report := capsys.readouterr().out)
        assert "(INTERRUPTED: complete = false)" in report.splitlines()[0]


def test_cli_run_writes_every_output(tmp_path):
    out = tmp_path / "cli"
    assert main(["run", "straight", "--out", str(out), "--duration", "3", "--export-frames", "--quiet"]) == 0
    for name in ("scenario.toml", "metrics.csv", "summary.json", "recording.rrd"):
        assert (out / name).is_file(), name
    pcds = sorted((out / "frames").glob("*.pcd"))
    assert len(pcds) == 30 and pcds[0].name == "000000.pcd"
    assert load_scenario(out / "scenario.toml").mount == load_scenario(catalogue_dir() / "straight.toml").mount


def test_oracle_mode_is_labelled_in_the_outputs(tmp_path):
    scenario = _short("straight", duration_s=15.0, **{"output.rrd": False, "calibrator.name": "wen2023-oracle"})
    result = run_scenario(scenario, tmp_path, progress=False)
    assert result.summary["calibrator"] == "wen2023-oracle (ORACLE: true detections given)"
    assert result.summary["final"]["err_deg"] < 0.1  # true detections, same downstream method


class _FailsFromFrame5:
    """A calibrator whose updates raise from its 5th frame on (the loop's failure policy under test)."""

    name, oracle = "fails", False

    def __init__(self, **params):
        self.frames = 0

    def update(self, scan):
        self.frames += 1
        if self.frames >= 5:
            raise RuntimeError("calibrator broke")
        from calib import Diagnostics, Estimate

        return Estimate(ready=False, R=np.eye(3), roll_deg=0.0, pitch_deg=0.0, yaw_deg=0.0, vehicles_fitted=0,
                        uncertainty_deg=180.0, diagnostics=Diagnostics())

    def reset(self):
        self.frames = 0


def test_a_calibrator_failing_n_frames_in_a_row_stops_the_run_incomplete_with_exit_1(tmp_path, monkeypatch):
    from calib import registry

    monkeypatch.setitem(registry.BUILTIN, "fails", _FailsFromFrame5)
    scenario = _short("straight", duration_s=3.0, **{"output.rrd": False, "calibrator.name": "fails",
                                                      "calibrator.max_consecutive_failures": 3,
                                                      "calibrator.runs_in": "thread"})  # registered here only
    result = run_scenario(scenario, tmp_path, progress=False)
    summary = json.loads((tmp_path / "summary.json").read_text())
    rows = read_metrics(tmp_path)
    # frames 4, 5, 6 fail: the run stops at 6, whichever later frames were in flight
    assert summary["complete"] is False and summary["frames"] == len(rows) == result.frames == 7
    assert [r["calib_error"] for r in rows] == [""] * 4 + ["RuntimeError: calibrator broke"] * 3
    assert summary["faults"]["calibrator_failures"] == 3
    assert "failed 3 frames in a row" in result.failure and summary["faults"]["stopped"] == result.failure
    assert not result.interrupted
    path = tmp_path / "s.toml"
    path.write_text(to_toml(scenario))
    assert main(["run", str(path), "--out", str(tmp_path / "cli"), "--quiet"]) == 1


def test_sumo_steps_shorter_than_a_revolution(tmp_path):
    scenario = _short("straight", duration_s=5.0, step_s=0.025, **{"output.rrd": False})
    result = run_scenario(scenario, tmp_path, progress=False)
    assert result.summary["complete"] and result.frames == 50 and result.summary["max_vehicles_in_view"] >= 1
