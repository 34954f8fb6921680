"""The CLI entry point: bad input gives one line on stderr and exit 2, nothing written."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tools.cli import EXIT_BAD_INPUT, catalogue_dir, main


def _scenario(tmp_path, body: str):
    path = tmp_path / "s.toml"
    path.write_text('name = "s"\nduration_s = 1.0\n' + body)
    return path


@pytest.mark.parametrize(("body", "expected"), [
    ("[road]\nlenght_m = 3\n", "unknown key 'road.lenght_m'; did you mean 'road.length_m'?"),
    ("[mount]\nroll_deg = 50\n", "mount.roll_deg = 50 is not allowed; expected (-45, 45]"),
    ("[mount]\nyaw_deg = -91\n", "mount.yaw_deg = -91 is not allowed; expected (-90, 90]"),
    ("[sensor]\nrate_hz = -1\n", "sensor.rate_hz = -1 is not allowed; expected (0, 100]"),
    ("[sensor]\nrange_noise_m = -0.01\n", "sensor.range_noise_m = -0.01 is not allowed; expected [0, 1]"),
    ("[sensor]\nmodel = \"ouster-os1-64\"\ncolumns = 1000\n", "sensor.columns = 1000"),
    ("[sensor]\nmodel = \"ouster-os1-64\"\nrate_hz = 5.0\n", "sensor.rate_hz = 5"),
])
def test_bad_scenario_exits_2_with_one_line(tmp_path, capsys, body, expected):
    out_dir = tmp_path / "out"
    assert main(["run", str(_scenario(tmp_path, body)), "--out", str(out_dir)]) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and expected in err and err.startswith("roadcal: error: ")
    assert not out_dir.exists()


def test_missing_scenario_file_names_the_path(tmp_path, capsys):
    assert main(["run", str(tmp_path / "missing.toml")]) == EXIT_BAD_INPUT
    assert f"scenario file not found: {tmp_path / 'missing.toml'}" in capsys.readouterr().err


def test_bad_override_from_the_command_line(tmp_path, capsys):
    assert main(["run", str(_scenario(tmp_path, "")), "--duration", "-3"]) == EXIT_BAD_INPUT
    assert "duration_s = -3.0 is not allowed" in capsys.readouterr().err


def test_console_script_exit_code_and_no_traceback(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "tools.cli", "run", str(_scenario(tmp_path, "bogus = 1\n"))],
                          capture_output=True, text=True, timeout=60, check=False)
    assert proc.returncode == EXIT_BAD_INPUT
    assert "Traceback" not in proc.stderr and proc.stderr.count("\n") == 1
    assert "unknown key 'bogus'" in proc.stderr


def test_scenarios_lists_the_catalogue(capsys):
    assert main(["scenarios"]) == 0
    out = capsys.readouterr().out
    for name in ("straight", "arc", "s_curve", "grade", "two_way", "bremen_highway"):
        assert name in out


def test_view_without_a_recording_is_bad_input(tmp_path, capsys):
    assert main(["view", str(tmp_path)]) == EXIT_BAD_INPUT
    assert f"no recording at {tmp_path / 'recording.rrd'}" in capsys.readouterr().err


def test_report_without_metrics_is_bad_input(tmp_path, capsys):
    assert main(["report", str(tmp_path)]) == EXIT_BAD_INPUT
    assert f"no metrics.csv in {tmp_path}" in capsys.readouterr().err


def test_unknown_sensor_lists_the_catalogue(tmp_path, capsys):
    assert main(["run", str(_scenario(tmp_path, '[sensor]\nmodel = "velodyne-vlp17"\n'))]) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert "velodyne-vlp17" in err and "velodyne-vlp16" in err and "ouster-os1-64" in err and err.count("\n") == 1


def test_unknown_calibrator_parameter_is_bad_input(tmp_path, capsys):
    assert main(["run", str(_scenario(tmp_path, '[calibrator]\nname = "wen2023"\nransac_iters = 5\n'))]) == 2
    err = capsys.readouterr().err
    assert "calibrator.ransac_iters: unknown parameter; did you mean 'calibrator.ransac_iterations'?" in err
    assert err.count("\n") == 1


def test_sweep_runs_each_scenario_and_writes_the_table(tmp_path, capsys):
    assert main(["sweep", "straight", "grade", "--duration", "4", "--out", str(tmp_path)]) == 0
    table = (tmp_path / "sweep.md").read_text().splitlines()
    assert table[0].startswith("| scenario | vehicles fitted |") and len(table) == 4
    assert table[2].startswith("| straight |") and table[3].startswith("| grade |")
    # a sweep is a stress plan over base scenarios: cells/ and results.csv like `roadcal stress`
    rows = _results(tmp_path)
    assert [Path(r["base"]).name for r in rows] == ["straight.toml", "grade.toml"]
    for r in rows:
        assert r["status"] == "ok" and (tmp_path / r["run_dir"] / "metrics.csv").read_text().count("\n") == 1 + 40


def _results(out):
    import csv

    with (out / "results.csv").open() as fh:
        return list(csv.DictReader(fh))


def test_sweep_runs_each_calibrator_side_by_side_on_the_same_scenario(tmp_path, capsys):
    assert main(["sweep", "straight", "--duration", "4", "--out", str(tmp_path),
                 "--calibrator", "wen2023", "--calibrator", "centreline"]) == 0
    table = (tmp_path / "sweep.md").read_text().splitlines()
    assert table[0].startswith("| scenario | calibrator | vehicles fitted |") and len(table) == 4
    assert table[2].startswith("| straight | wen2023 |") and table[3].startswith("| straight | centreline |")
    rows = _results(tmp_path)  # one cell per calibrator, sharing the scenario's simulation
    assert [r["calibrator.name"] for r in rows] == ["wen2023", "centreline"]
    for r in rows:
        assert r["status"] == "ok" and (tmp_path / r["run_dir"] / "metrics.csv").read_text().count("\n") == 1 + 40
    assert main(["sweep", "straight", "--out", str(tmp_path / "o"), "--calibrator", "nope"]) == 2
    assert not (tmp_path / "o").exists()


def test_sweep_validates_every_scenario_before_running(tmp_path, capsys):
    assert main(["sweep", "straight", str(tmp_path / "missing.toml"), "--out", str(tmp_path / "o")]) == 2
    assert not (tmp_path / "o").exists()


def test_bench_without_a_name_runs_every_bench_in_turn_with_its_json(capsys, monkeypatch):
    """`roadcal bench --json` parses to no name; the dispatch then runs the benches in BENCHES' order (here
    raycast, calib and loop with one frame each, the option they share; `stress` is left out: its worker
    pool and Ray start cost tens of seconds), each printing its one JSON
    object whose headline case is DESIGN.md's and whose figures are the frames, rays and vehicles asked for."""
    import argparse

    from tools import cli
    from tools.cli import _cmd_bench, _parser

    args = _parser().parse_args(["bench", "--json"])
    assert args.name is None and args.json and set(cli.BENCHES) >= {"raycast", "calib", "loop"}
    monkeypatch.setattr(cli, "BENCHES", ("raycast", "calib", "loop"))
    assert _cmd_bench(argparse.Namespace(name=None, json=True, rest=["--frames", "1"])) == 0
    objs = [json.loads(line) for line in capsys.readouterr().out.splitlines() if line.startswith("{")]
    assert [o["bench"] for o in objs] == ["raycast", "calib", "loop"]
    raycast, calib, loop = (next(o for o in objs if o["bench"] == b) for b in ("raycast", "calib", "loop"))
    for o in (raycast, calib, loop):  # the top-level figures are the headline case's
        head = next(c for c in o["cases"] if c["case"] == o["case"])
        assert o["ratio"] == head["ratio"] > 0
    # raycast: OS1-128 2048x10 with 40 moving vehicles on 2 threads; one frame's returns, vehicles among them
    assert raycast["case"] == "os1-128 2048x10, 40 vehicles, 2 threads"
    for c in raycast["cases"]:
        assert c["rays"] == (128 * 2048 if "os1-128" in c["case"] else 64 * 1024)
        assert 0 < c["vehicle_points"] < c["points"] <= c["rays"] and c["triangles"] > 0
    assert sorted(c["threads"] for c in raycast["cases"]) == [1, 1, 2]
    one, two = (next(c for c in raycast["cases"] if c["case"] == f"os1-128 2048x10, 40 vehicles, {n}")
                for n in ("1 thread", "2 threads"))
    assert one["raw_ms"] == two["raw_ms"]  # one raw cast timed in turn with both scans
    assert raycast["threads_2_over_1"] == pytest.approx(two["project_ms"] / one["project_ms"], abs=0.002)
    # calib: the simulator's OS1-128 frames (about 40 vehicles in view) first, then the synthetic cases
    assert calib["case"] == "sim-os1-128-2048x10-40veh" and calib["cases"][0]["case"] == calib["case"]
    sim = calib["cases"][0]
    assert sim["frames"] == 1 and sim["rays_per_frame"] == 128 * 2048 and 20 <= sim["vehicles_in_view"] <= 60
    assert 0 < sim["points_per_frame"] < sim["rays_per_frame"]
    # loop: one frame per case (0.1 s at 10 Hz), recording off and on for both scenarios
    assert loop["case"] == "os1-128 2048x10, ~40 vehicles, recording off"
    assert [c["frames"] for c in loop["cases"]] == [1, 1, 1, 1]
    assert all(len(c["loop_s_runs"]) == 3 and c["loop_s"] == sorted(c["loop_s_runs"])[1] for c in loop["cases"])
    assert [c["case"].endswith(("recording off", "recording on")[i % 2]) for i, c in enumerate(loop["cases"])] == [True] * 4
    assert {c["rays"] for c in loop["cases"]} == {64 * 1024, 128 * 2048}
    assert all(c["sim_s"] == pytest.approx(0.1) for c in loop["cases"])
    # raw_casts_per_frame: loop time per frame over the raw cast of that frame's rays, targets by recording
    assert loop["raw_casts_per_frame"] == loop["cases"][2]["raw_casts_per_frame"]
    for c in loop["cases"]:
        assert c["raw_casts_per_frame"] == pytest.approx(c["loop_s"] / c["frames"] / (c["raw_cast_ms"] / 1e3),
                                                         rel=0.02, abs=0.002)
        assert c["raw_casts_target"] == (0.7 if c["case"].endswith("recording on") else 0.5)


def test_sensors_lists_every_model_with_its_beam_table(capsys):
    import csv

    from sim.sensor.catalogue import sensor_catalogue

    assert main(["sensors"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert [ln.split()[0] for ln in lines] == list(sensor_catalogue())
    data = Path(__file__).resolve().parents[1] / "sim" / "sensor" / "sensor_data"
    # beams and elevation span read straight from the shipped vendor tables (not through the catalogue)
    for name, fname in (("velodyne-vlp16", "velodyne_vlp16_beams.csv"), ("ouster-os1-64", "ouster_os1_64_beams.csv"),
                        ("hesai-pandar64", "hesai_pandar64_beams.csv"),
                        ("robosense-ruby-plus", "robosense_rubyplus_beams.csv")):
        with open(data / fname, newline="") as f:
            el = [float(r["elevation_deg"]) for r in csv.DictReader(f)]
        (line,) = [ln for ln in lines if ln.split()[0] == name]
        assert f" {len(el)} beams " in line and f"el {min(el):+6.2f}..{max(el):+6.2f} deg" in line, line
        assert "(native)" in line


def test_seed_and_no_rrd_from_the_command_line(tmp_path):
    """--seed is the scenario's seed (the same run as seed = N in the file, byte for byte) and --no-rrd
    writes no recording while every other output is there."""
    from sim.config import load_scenario, with_overrides
    from sim.loop.run import run_scenario

    out = tmp_path / "cli"
    assert main(["run", "straight", "--duration", "2", "--seed", "7", "--no-rrd", "--out", str(out), "--quiet"]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["metrics.csv", "scenario.toml", "summary.json"]
    written = load_scenario(out / "scenario.toml")
    assert written.seed == 7 and written.output.rrd is False
    assert json.loads((out / "summary.json").read_text())["seed"] == 7
    same = with_overrides(load_scenario(catalogue_dir() / "straight.toml"), seed=7, duration_s=2.0,
                          **{"output.rrd": False})
    run_scenario(same, tmp_path / "lib", progress=False)
    assert (out / "metrics.csv").read_bytes() == (tmp_path / "lib" / "metrics.csv").read_bytes()


@pytest.mark.parametrize("name", ["../../x", "a/b", "..", ".hidden", "-x", "a b", "x;y", ""])
def test_a_scenario_name_is_a_plain_file_name(tmp_path, capsys, name):
    path = tmp_path / "s.toml"
    path.write_text(f'name = "{name}"\nduration_s = 1.0\n')
    assert main(["run", str(path), "--no-rrd"]) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"name = {name!r} is not allowed; expected a plain file name" in err
    assert not (tmp_path.parent / "x").exists() and not (tmp_path / "runs").exists()


def test_catalogue_names_are_plain_names_and_unknown_ones_list_the_catalogue(capsys):
    assert main(["run", "a b"]) == EXIT_BAD_INPUT
    assert "scenario = 'a b' is not allowed; expected a plain file name" in capsys.readouterr().err
    assert main(["run", "nosuch"]) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert "scenario 'nosuch' is not in the catalogue" in err and "straight" in err and err.count("\n") == 1
    assert main(["run", "../../straight"]) == EXIT_BAD_INPUT  # a path: taken as given, not in the catalogue
    assert "scenario file not found: ../../straight" in capsys.readouterr().err


def test_output_dir_names_only_the_scenario(tmp_path, capsys):
    path = tmp_path / "s.toml"
    path.write_text('name = "s"\nduration_s = 1.0\n[output]\ndir = "runs/{nmae}"\n')
    assert main(["run", str(path)]) == EXIT_BAD_INPUT
    assert "output.dir = 'runs/{nmae}' is not allowed; expected a folder, optionally with {name}" in (
        capsys.readouterr().err)


def test_calibrator_from_the_command_line(tmp_path, capsys):
    """--calibrator overrides calibrator.name (written back and named in the summary); a name that is not
    registered is bad input, naming the known ones."""
    from sim.config import load_scenario

    out = tmp_path / "w"
    assert main(["run", "straight", "--duration", "1", "--calibrator", "wen2023", "--no-rrd", "--out", str(out),
                 "--quiet"]) == 0
    assert load_scenario(out / "scenario.toml").calibrator.name == "wen2023"
    assert json.loads((out / "summary.json").read_text())["calibrator"] == "wen2023"
    capsys.readouterr()
    assert main(["run", "straight", "--calibrator", "nosuch", "--out", str(tmp_path / "x")]) == EXIT_BAD_INPUT
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "'nosuch'" in err and "wen2023" in err
