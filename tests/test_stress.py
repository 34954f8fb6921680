"""`roadcal stress`: plan expansion and validation, then real (tiny) runs: outputs, resume after Ctrl-C, a
failed cell, --check, the shared simulation against solo runs, and the same results.csv from a local pool
and from a real local Ray."""

import csv
import json
import os
import signal
import statistics
import subprocess
import sys
import time

import pytest

from sim.errors import ScenarioError
from sim.loop.run import run_scenario
from sim.stress.cells import expand
from sim.stress.plan import expand_range, load_plan
from sim.stress.runner import jobs, tasks
from tools.cli import find_scenario, main
from tools.stress import find_plan, plans_dir
from tools.stress_report import panel_title

SMOKE = plans_dir() / "smoke.toml"
TINY_SET = """
[set]
duration_s = 6.0
"road.length_m" = 300.0
"road.environment.clutter" = 0.0
"sensor.columns" = 512
"mount.station_m" = 150.0
"output.rrd" = false
"""


def _plan(tmp_path, body: str, name: str = "p"):
    path = tmp_path / f"{name}.toml"
    path.write_text(f'name = "{name}"\nbase = "straight"\n' + body)
    return path


def _load(path):
    plan = load_plan(path, find_base=find_scenario)
    return plan, expand(plan)


# ---- expansion ---------------------------------------------------------------------------------------

@pytest.mark.parametrize(("spec", "expected"), [
    ({"start": -8.0, "stop": 8.0, "step": 4.0}, (-8.0, -4.0, 0.0, 4.0, 8.0)),  # stop on the grid: included
    ({"start": 0.0, "stop": 1.0, "step": 0.3}, (0.0, 0.3, 0.6, 0.9)),  # stop off the grid: not reached
    ({"start": 0.1, "stop": 0.3, "step": 0.1}, (0.1, 0.2, 0.3)),  # 0.1 + 2 * 0.1 is 0.30000000000000004
    ({"start": 100, "stop": 1500, "step": 700}, (100, 800, 1500)),  # integers stay integers
    ({"start": 3.0, "stop": 1.0, "step": -1.0}, (3.0, 2.0, 1.0)),
    ({"start": 5, "stop": 5, "step": 1}, (5,)),
])
def test_range_includes_stop_when_on_the_grid(spec, expected):
    values = expand_range("here", spec)
    assert values == expected and [type(v) for v in values] == [type(v) for v in expected]


def test_grid_is_the_cartesian_product_and_zip_advances_together(tmp_path):
    axes = '[axes]\n"mount.height_m" = [5.0, 7.0, 9.0]\n"mount.offset_m" = { start = 4.0, stop = 8.0, step = 2.0 }\n'
    plan, cells = _load(_plan(tmp_path, TINY_SET + axes))
    assert [tuple(c.values.values()) for c in cells] == [
        (h, o) for h in (5.0, 7.0, 9.0) for o in (4.0, 6.0, 8.0)]
    assert [(c.scenario.mount.height_m, c.scenario.mount.offset_m) for c in cells][4] == (7.0, 6.0)
    assert all(c.scenario.duration_s == 6.0 and c.scenario.road.length_m == 300.0 for c in cells)  # [set]
    assert plan.seeds == () and {j.seed for j in jobs(cells, plan.seeds)} == {42}  # the base's seed
    zplan, zcells = _load(_plan(tmp_path, 'mode = "zip"\nseeds = { start = 1, stop = 3, step = 1 }\n' + TINY_SET + axes,
                                name="z"))
    assert [tuple(c.values.values()) for c in zcells] == [(5.0, 4.0), (7.0, 6.0), (9.0, 8.0)]
    assert zplan.seeds == (1, 2, 3)


def test_an_axis_of_several_keys_moves_them_together_inside_the_grid(tmp_path):
    axes = ('[axes]\n"road.kind, road.radius_m, road.angle_deg" = [["arc", 100.0, 137.5], ["s_curve", 800.0, 17.2]]\n'
            '"mount.station_m" = [0.0, 120.0]\n')
    plan, cells = _load(_plan(tmp_path, TINY_SET.replace('"mount.station_m" = 150.0\n', "") + axes))
    assert plan.keys == ["road.kind", "road.radius_m", "road.angle_deg", "mount.station_m"]
    assert [(c.scenario.road.kind, c.scenario.road.radius_m, c.scenario.road.angle_deg, c.scenario.mount.station_m)
            for c in cells] == [("arc", 100.0, 137.5, 0.0), ("arc", 100.0, 137.5, 120.0),
                                ("s_curve", 800.0, 17.2, 0.0), ("s_curve", 800.0, 17.2, 120.0)]
    assert plan.values_of("road.radius_m") == [100.0, 800.0]


def test_cell_ids_are_stable_hashes_of_the_resolved_scenario(tmp_path):
    body = TINY_SET + '[axes]\n"mount.height_m" = [5.0, 7.0]\n"calibrator.name" = ["wen2023", "centreline"]\n'
    _, cells = _load(_plan(tmp_path, body))
    # nested tables and quoted dotted keys are the same plan; its ids do not depend on the plan's name or order
    nested = body.replace('"mount.station_m" = 150.0\n', "").replace("[axes]", "[set.mount]\nstation_m = 150.0\n[axes]")
    _, again = _load(_plan(tmp_path, nested.replace('[5.0, 7.0]', '[7.0, 5.0]'), name="other"))
    assert {c.id for c in cells} == {c.id for c in again} and len({c.id for c in cells}) == 4
    # cells that differ only in calibrator.* share one simulation per seed
    assert len(tasks(jobs(cells, (1, 2)))) == 4 and all(len(t) == 2 for t in tasks(jobs(cells, (1, 2))))
    assert len({c.group for c in cells}) == 2


def test_every_shipped_plan_expands_and_validates():
    shipped = sorted(plans_dir().glob("*.toml"))
    assert {"smoke"} <= {p.stem for p in shipped}
    for path in shipped:
        plan, cells = _load(path)
        assert plan.name == path.stem and cells, path
        assert find_plan(path.stem) == path


# ---- validation: exit 2 naming the axis and the cell, nothing written ---------------------------------

@pytest.mark.parametrize(("body", "expected"), [
    ('[axes]\n"road.radus_m" = [100, 200]\n',
     "axis 'road.radus_m', cell 1 of 2 (road.radus_m=100): unknown key 'road.radus_m'; did you mean 'road.radius_m'?"),
    ('[axes]\n"mount.height_m" = [5.0, 7.0]\n"mount.roll_deg" = [0.0, 50.0]\n',
     ("axis 'mount.roll_deg', cell 2 of 4 (mount.height_m=5.0, mount.roll_deg=50.0): mount.roll_deg = 50.0 is not "
      "allowed; expected (-45, 45]")),
    ('[axes]\n"road.grade_end_pct" = [0.0, 2.0]\n',  # a cross-key check: the axis it names is blamed
     ("axis 'road.grade_end_pct', cell 2 of 2 (road.grade_end_pct=2.0): road.grade_end_pct = 2.0 is not allowed; "
      "expected 0 unless road.vertical_curve_m > 0")),
    ('[axes]\n"road.radius_m, road.angle_deg" = [[100.0, 10.0], [200.0]]\n',
     "axis 'road.radius_m, road.angle_deg': value [200.0] is not allowed; expected a list of 2 values"),
    ('[axes]\n"calibrator.name" = ["wen2023", "wen2024"]\n',
     "cell 2 of 2 (calibrator.name=wen2024): calibrator 'wen2024' is not registered"),
    ('[axes]\n"sensor.columns" = [512, 1000]\n', "cell 2 of 2 (sensor.columns=1000): sensor.columns = 1000 is not supported"),
    ('mode = "zip"\n[axes]\n"mount.height_m" = [5.0, 7.0]\n"mount.offset_m" = [1.0]\n',
     "mode = 'zip' needs axes of one length; got mount.height_m: 2, mount.offset_m: 1"),
    ('[axes]\n"mount.height_m" = { start = 5.0, stop = 1.0, step = 1.0 }\n',
     "axis 'mount.height_m': range step = 1.0 does not lead from 5.0 to 1.0"),
    ('[axes]\n"mount.height_m" = []\n', "axis 'mount.height_m' = [] is not allowed"),
    ('[axes]\n"mount.height_m" = [5.0, 5.0]\n', "cell 2 of 2 (mount.height_m=5.0) is the same scenario as cell 1"),
    ('[set]\n"mount.heigth_m" = 5.0\n', "[set] 'mount.heigth_m': unknown key 'mount.heigth_m'; did you mean 'mount.height_m'?"),
    ('seeds = [1, -2]\n', "seeds = [1, -2] is not allowed"),
    ('axs = 1\n', "unknown key 'axs'; did you mean 'axes'?"),
    ('[pass]\nerr = 0.1\n', "unknown key 'pass.err'; did you mean 'pass.err_deg'?"),
])
def test_bad_plan_exits_2_naming_axis_and_cell(tmp_path, capsys, body, expected):
    path = _plan(tmp_path, body)
    out = tmp_path / "out"
    assert main(["stress", str(path), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"roadcal: error: {path}: ") and err.count("\n") == 1, err
    assert expected in err, err
    assert not out.exists()


def test_missing_plan_and_missing_base(tmp_path, capsys):
    assert main(["stress", str(tmp_path / "nope.toml")]) == 2
    assert f"plan file not found: {tmp_path / 'nope.toml'}" in capsys.readouterr().err
    path = tmp_path / "p.toml"
    path.write_text('name = "p"\nbase = "no_such_scenario"\n')
    assert main(["stress", str(path)]) == 2
    assert "scenario 'no_such_scenario' is not in the catalogue" in capsys.readouterr().err
    assert main(["stress", "../../smoke"]) == 2  # a path, taken as given: not the shipped plan
    assert "plan file not found: ../../smoke" in capsys.readouterr().err
    assert main(["stress", "a b"]) == 2
    assert "plan = 'a b' is not allowed; expected a plain file name" in capsys.readouterr().err
    path.write_text('name = "../up"\nbase = "straight"\n')
    assert main(["stress", str(path)]) == 2
    assert "name = '../up' is not allowed; expected a plain file name" in capsys.readouterr().err


# ---- real runs ---------------------------------------------------------------------------------------

def _rows(out):
    with (out / "results.csv").open() as fh:
        return list(csv.DictReader(fh))


def _without_wall(out) -> list[list[str]]:
    """results.csv without wall_s, the one column that is a measured time."""
    with (out / "results.csv").open() as fh:
        rows = list(csv.reader(fh))
    i = rows[0].index("wall_s")
    return [r[:i] + r[i + 1:] for r in rows]


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    """The shipped smoke plan, in this process (--workers 1)."""
    out = tmp_path_factory.mktemp("smoke")
    t0 = time.perf_counter()
    rc = main(["stress", "smoke", "--out", str(out), "--workers", "1", "--quiet"])
    return out, rc, time.perf_counter() - t0


def test_smoke_plan_writes_every_output(smoke):
    out, rc, wall_s = smoke
    assert rc == 0 and wall_s < 60.0  # "runs in under a minute"
    plan, cells = _load(SMOKE)
    rows = _rows(out)
    assert [(r["cell"], int(r["seed"])) for r in rows] == [(c.id, s) for c in cells for s in plan.seeds]
    assert list(rows[0])[:4] == ["cell", "seed", "mount.height_m", "calibrator.name"]
    for r, c in zip(rows, cells):
        assert r["status"] == "ok" and r["error"] == "" and r["run_dir"] == f"cells/{c.id}-s1"
        summary = json.loads((out / r["run_dir"] / "summary.json").read_text())
        assert summary["complete"] and summary["calibrator"].startswith(c.values["calibrator.name"])
        assert float(r["err_deg"]) == pytest.approx(summary["final"]["err_deg"], abs=1e-6)
        # the calibrator's own uncertainty at the end, beside its error
        assert float(r["uncertainty_deg"]) == pytest.approx(summary["final"]["uncertainty_deg"], abs=1e-6)
        assert float(r["uncertainty_deg"]) > 0
        assert int(r["vehicles_fitted"]) == summary["vehicles_fitted"] >= 1
        assert float(r["rmse_calibrated_m"]) < float(r["rmse_uncalibrated_m"])  # 2.5 deg of yaw uncorrected
        assert (out / r["run_dir"] / "metrics.csv").is_file() and (out / r["run_dir"] / "scenario.toml").is_file()
    assert load_plan(out / "plan.toml", find_base=find_scenario).axes == plan.axes  # plan.toml re-reads
    summary_md = (out / "summary.md").read_text()
    for c in cells:
        assert f"| {c.id} | {c.values['mount.height_m']} | {c.values['calibrator.name']} | 1/1 |" in summary_md
    # per axis value: how many runs' errors lie within their own uncertainty, and the median ratio
    for name in {c.values["calibrator.name"] for c in cells}:
        mine = [r for r in rows if r["calibrator.name"] == name]
        covered = sum(float(r["err_deg"]) <= float(r["uncertainty_deg"]) for r in mine)
        ratio = statistics.median(float(r["err_deg"]) / float(r["uncertainty_deg"]) for r in mine)
        line = next(x for x in summary_md.splitlines() if x.startswith(f"| {name} | "))
        assert line.endswith(f"| {covered}/{len(mine)} | {ratio:.2f} |"), line
    png = out / "heatmap_mount.height_m_vs_calibrator.name.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_shared_simulation_writes_what_each_cell_writes_alone(smoke, tmp_path):
    out, _, _ = smoke
    _, cells = _load(SMOKE)
    shared = [c for c in cells if c.group == cells[0].group]
    assert {c.values["calibrator.name"] for c in shared} == {"centreline", "wen2023", "wen2023-oracle"}
    for c in shared:
        alone = run_scenario(load_scenario_seeded(c, 1), tmp_path / c.id, progress=False)
        assert (alone.out_dir / "metrics.csv").read_bytes() == (out / "cells" / f"{c.id}-s1" / "metrics.csv").read_bytes()
    # the calibrators saw the same frames yet their estimates differ (the oracle is handed the true detections)
    assert len({(out / "cells" / f"{c.id}-s1" / "metrics.csv").read_text() for c in shared}) == 3


def load_scenario_seeded(cell, seed):
    import dataclasses

    return dataclasses.replace(cell.scenario, seed=seed)


def test_check_exits_1_when_a_cell_misses_pass(smoke, tmp_path, capsys):
    out, _, _ = smoke
    before = {p: p.stat().st_mtime_ns for p in (out / "cells").rglob("metrics.csv")}
    strict = tmp_path / "smoke.toml"
    strict.write_text(SMOKE.read_text().replace("err_deg = 0.1", "err_deg = 0.000001"))
    assert main(["stress", str(strict), "--out", str(out), "--check", "--quiet"]) == 1  # resumed: nothing reruns
    assert "--check: 6 of 6 cells missed [pass]" in capsys.readouterr().err
    loose = tmp_path / "loose.toml"
    loose.write_text(SMOKE.read_text().replace("err_deg = 0.1", "err_deg = 10.0"))
    assert main(["stress", str(loose), "--out", str(out), "--check", "--quiet"]) == 0
    assert before == {p: p.stat().st_mtime_ns for p in (out / "cells").rglob("metrics.csv")}


def test_a_failed_cell_is_recorded_and_the_rest_go_on(tmp_path):
    # a station beyond the 300 m road passes the plan's checks (it needs the network) and fails in the run
    path = _plan(tmp_path, TINY_SET.replace('"mount.station_m" = 150.0\n', "").replace("6.0", "3.0", 1)
                 + '[axes]\n"mount.station_m" = [5000.0, 150.0]\n')
    out = tmp_path / "out"
    assert main(["stress", str(path), "--out", str(out), "--workers", "1", "--quiet"]) == 1
    failed, ok = _rows(out)
    assert failed["status"] == "failed" and "ScenarioError: mount.station_m = 5000 is not allowed" in failed["error"]
    assert failed["err_deg"] == "" and ok["status"] == "ok" and ok["error"] == ""


def test_ctrl_c_keeps_what_finished_and_a_rerun_resumes(tmp_path):
    # Ctrl-C as a terminal sends it (to the process group) while a pool of 2 runs 6 cells: once the first
    # has finished, at most 2 are running and 1 handed over to a worker; the last cannot have started
    path = _plan(tmp_path, TINY_SET + '[axes]\n"mount.height_m" = [5.0, 6.0, 7.0, 8.0, 9.0, 10.0]\n')
    out = tmp_path / "out"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    proc = subprocess.Popen([sys.executable, "-m", "tools.cli", "stress", str(path), "--out", str(out),
                             "--workers", "2", "--quiet"], env=env, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    deadline = time.monotonic() + 60
    while not any('"complete": true' in p.read_text() for p in out.glob("cells/*/summary.json")):
        assert proc.poll() is None and time.monotonic() < deadline
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGINT)
    _, stderr = proc.communicate(timeout=60)
    first = [r["status"] for r in _rows(out)]
    assert proc.returncode == 130, (stderr, first)
    assert "Traceback" not in stderr
    assert "ok" in first and first[-1] == "interrupted" and set(first) == {"ok", "interrupted"}
    done = {r["run_dir"]: (out / r["run_dir"] / "metrics.csv").stat().st_mtime_ns for r in _rows(out)
            if r["status"] == "ok"}
    assert main(["stress", str(path), "--out", str(out), "--workers", "1", "--quiet"]) == 0
    assert [r["status"] for r in _rows(out)] == ["ok"] * 6
    assert done == {d: (out / d / "metrics.csv").stat().st_mtime_ns for d in done}  # not redone


def test_local_pool_and_ray_give_the_same_results(smoke, tmp_path):
    out, _, _ = smoke
    pool, ray_out = tmp_path / "pool", tmp_path / "ray"
    assert main(["stress", "smoke", "--out", str(pool), "--workers", "2", "--quiet"]) == 0
    assert main(["stress", "smoke", "--out", str(ray_out), "--workers", "2", "--ray", "--quiet"]) == 0
    assert _without_wall(pool) == _without_wall(out) == _without_wall(ray_out)
    for r in _rows(out):
        serial = (out / r["run_dir"] / "metrics.csv").read_bytes()
        assert (pool / r["run_dir"] / "metrics.csv").read_bytes() == serial
        assert (ray_out / r["run_dir"] / "metrics.csv").read_bytes() == serial


def test_a_plan_needs_a_name_and_a_base(tmp_path):
    path = tmp_path / "p.toml"
    path.write_text('name = "p"\n')
    with pytest.raises(ScenarioError, match="missing required key 'base'"):
        load_plan(path)


def test_heatmap_panel_titles_use_short_key_names_and_wrap():
    # full dotted keys ran into the next panel's title; a calibrator keeps its key's group name
    title = panel_title(["mount.station_m, mount.offset_m", "calibrator.name"], ("137.0/6.0", "centreline"), 30)
    assert title == "station_m/offset_m=137.0/6.0,\ncalibrator=centreline"
    assert all(len(line) <= 30 for line in title.splitlines())
