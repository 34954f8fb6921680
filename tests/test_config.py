"""Scenario files: strict validation with one-line errors, defaults, resolved-file round trip."""

import dataclasses
import tomllib
from pathlib import Path

import pytest
import tomli_w

from sim.config import (
    Scenario,
    ScenarioError,
    load_scenario,
    parse_scenario,
    to_toml,
    with_absolute_paths,
    with_overrides,
)
from tools.cli import catalogue_dir


def test_defaults_fill_every_section():
    s = parse_scenario({"name": "x"})
    assert s.road.kind == "straight" and s.sensor.model == "ouster-os1-64" and s.mount.height_m == 6.0
    assert s.events == () and s.calibrator.name == "centreline"


def test_resolved_toml_round_trips_exactly():
    s = parse_scenario({"name": "x", "mount": {"yaw_deg": 6}, "calibrator": {"name": "wen2023", "k": 3},
                        "events": [{"at_s": 5.0, "droll_deg": 1.5}]}, "f.toml")
    again = parse_scenario(tomllib.loads(to_toml(s)), "f.toml")
    assert again == s
    assert again.calibrator.params == {"k": 3}


@pytest.mark.parametrize("path", sorted(catalogue_dir().glob("*.toml")), ids=lambda p: p.stem)
def test_catalogue_scenarios_load(path: Path):
    s = load_scenario(path)
    assert isinstance(s, Scenario) and s.name == path.stem and s.description


@pytest.mark.parametrize(("data", "message"), [
    ({"name": "x", "rodd": {}}, "f.toml: unknown key 'rodd'; did you mean 'road'?"),
    ({"name": "x", "road": {"lenght_m": 3}}, "f.toml: unknown key 'road.lenght_m'; did you mean 'road.length_m'?"),
    ({"name": "x", "mount": {"yaw_deg": 95}}, "f.toml: mount.yaw_deg = 95 is not allowed; expected (-90, 90]"),
    ({"name": "x", "sensor": {"rate_hz": 0}}, "f.toml: sensor.rate_hz = 0 is not allowed; expected (0, 100]"),
    ({"name": "x", "sensor": {"range_noise_m": -0.1}},
     "f.toml: sensor.range_noise_m = -0.1 is not allowed; expected [0, 1]"),
    ({"name": "x", "road": {"lanes": 2.5}}, "f.toml: road.lanes = 2.5 is not allowed; expected an integer [1, 8]"),
    ({"name": "x", "road": {"kind": "spiral"}},
     "f.toml: road.kind = 'spiral' is not allowed; expected one of straight | arc | s_curve | net | opendrive | intersection"),
    ({"name": "x", "output": {"rrd": "yes"}}, "f.toml: output.rrd = 'yes' is not allowed; expected true or false"),
    ({"name": "x", "traffic": {"vtype_mix": {"car": 1.0}}},
     "f.toml: traffic.vtype_mix.car is not a vehicle type; allowed: passenger, truck, bus, motorcycle"),
    ({"name": "x", "road": {"kind": "net"}}, "f.toml: road.path is required when road.kind = 'net'"),
    ({"name": "x", "events": [{"at_s": -1}]}, "f.toml: events[0].at_s = -1 is not allowed; expected >= 0"),
    ({"name": "x", "events": [{"at_s": 1, "dyaw": 2}]},
     "f.toml: unknown key 'events[0].dyaw'; did you mean 'events[0].dyaw_deg'?"),
    ({}, "f.toml: missing required key 'name'"),
    ({"name": "x", "traffic": {"vtype_mix": {"truck": 1.5}}},
     "f.toml: traffic.vtype_mix.truck = 1.5 is not allowed; expected a share in [0, 1]"),
    ({"name": "x", "traffic": {"vtype_mix": {"truck": 0}}},
     "f.toml: traffic.vtype_mix = {'truck': 0} is not allowed; expected shares that sum to more than 0"),
    ({"name": "x", "traffic": {"vtype_mix": 3}}, "f.toml: traffic.vtype_mix = 3 is not allowed; expected a table"),
    ({"name": "x", "road": {"kind": "net", "path": "a.net.xml"}},
     "f.toml: road.reference_edge is required when road.kind = 'net'"),
    ({"name": "x", "road": 3}, "f.toml: road = 3 is not allowed; expected a table"),
    ({"name": "x", "events": {"at_s": 1}},
     "f.toml: events = {'at_s': 1} is not allowed; expected an array of tables ([[events]])"),
    ({"name": "x", "seed": True}, "f.toml: seed = True is not allowed; expected an integer [0, 2147483647]"),
    ({"name": "x", "road": {"lanes": "3"}}, "f.toml: road.lanes = '3' is not allowed; expected an integer [1, 8]"),
    ({"name": "x", "duration_s": float("inf")},
     "f.toml: duration_s = inf is not allowed; expected a finite number (0, 86400]"),
    ({"name": 5}, "f.toml: name = 5 is not allowed; expected a string"),
])
def test_bad_values_give_one_line_naming_key_value_and_allowed(data, message):
    with pytest.raises(ScenarioError) as err:
        parse_scenario(data, "f.toml")
    assert str(err.value) == message
    assert "\n" not in str(err.value)


def test_missing_file_names_the_path(tmp_path):
    with pytest.raises(ScenarioError, match=f"scenario file not found: {tmp_path / 'nope.toml'}"):
        load_scenario(tmp_path / "nope.toml")


def test_unreadable_file_is_one_line(tmp_path):
    with pytest.raises(ScenarioError) as err:
        load_scenario(tmp_path)  # a folder, not a file
    assert str(err.value) == f"cannot read scenario file {tmp_path}: Is a directory"


def test_invalid_toml_is_one_line(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("name = \n")
    with pytest.raises(ScenarioError) as err:
        load_scenario(bad)
    assert str(err.value).startswith(f"{bad}: not valid TOML") and "\n" not in str(err.value)


def test_overrides_are_validated_like_the_file():
    s = parse_scenario({"name": "x"}, "f.toml")
    assert with_overrides(s, **{"mount.yaw_deg": 3.0}).mount.yaw_deg == 3.0
    with pytest.raises(ScenarioError, match="duration_s = -1"):
        with_overrides(s, duration_s=-1)


def test_written_copy_has_absolute_paths_so_it_reruns_from_the_run_folder(tmp_path):
    site = tmp_path / "site"
    site.mkdir()
    (site / "s.toml").write_text('name = "s"\n[road]\nkind = "net"\npath = "nets/x.net.xml"\nreference_edge = "e"\n'
                                 '[traffic]\nroutes = "sumo:tools/game/highway/highway.rou.xml"\n'
                                 '[sensor]\nmodel = "file:beams.csv"\n')
    copy = with_absolute_paths(load_scenario(site / "s.toml"))
    assert copy.road.path == str(site / "nets/x.net.xml")
    assert copy.traffic.routes == "sumo:tools/game/highway/highway.rou.xml"
    assert copy.sensor.model == f"file:{site / 'beams.csv'}"
    run = tmp_path / "runs" / "s"
    run.mkdir(parents=True)
    (run / "scenario.toml").write_text(to_toml(copy))
    assert load_scenario(run / "scenario.toml").road.path == copy.road.path


HOSTILE_DESCRIPTION = 'line one\nline two\ttab \x01\x1f\x7f "quoted" \\back\\slash \u00e9\u2014\U0001f697 [x] = 1'
HOSTILE_PARAMS = {"key with spaces": 1.5, "dotted.key": "a = b", "quote\"key": True, "": 3, "ünï": [1, 2]}


class _AcceptsAnyParams:
    """wen2023 that takes (and keeps) any extra calibrator keys, so hostile keys reach the run folder."""

    def __new__(cls, seed: int = 0, **params):
        from calib.wen2023 import Wen2023

        cal = Wen2023(seed=seed)
        cal.extra_params = params
        return cal


def test_hostile_strings_survive_the_run_folder_and_rerun(tmp_path, monkeypatch):
    """A description with newlines and control characters and calibrator keys that are not bare words
    round-trip through a real run's scenario.toml, and that file re-runs to byte-identical metrics."""
    from calib import registry
    from tools.cli import main

    monkeypatch.setitem(registry.BUILTIN, "any-params", _AcceptsAnyParams)
    data = tomllib.loads((catalogue_dir() / "straight.toml").read_text())
    data.update(description=HOSTILE_DESCRIPTION, duration_s=1.0, output={"rrd": False},
                calibrator={"name": "any-params", "runs_in": "thread", **HOSTILE_PARAMS})  # registered here only
    src = tmp_path / "hostile.toml"
    src.write_text(tomli_w.dumps(data), encoding="utf-8")  # the input file is not the writer under test
    assert main(["run", str(src), "--out", str(tmp_path / "first"), "--quiet"]) == 0
    written = tmp_path / "first" / "scenario.toml"
    again = load_scenario(written)
    assert again.description == HOSTILE_DESCRIPTION
    assert again.calibrator.params == HOSTILE_PARAMS
    assert again == dataclasses.replace(load_scenario(src), source=again.source)
    # re-runnable as is, from the run folder, to the same metrics
    assert main(["run", str(written), "--out", str(tmp_path / "second"), "--quiet"]) == 0
    first, second = ((tmp_path / d / "metrics.csv").read_bytes() for d in ("first", "second"))
    assert first == second and first.count(b"\n") == 11  # header + 10 frames
