"""The registry, parameter validation and the public types."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from calib import CalibConfigError, Calibrator, Estimate, Scan, available_calibrators, make_calibrator


def test_builtins_are_registered_and_satisfy_the_protocol():
    names = available_calibrators()
    assert names[:3] == ["centreline", "wen2023", "wen2023-oracle"]
    cal = make_calibrator("wen2023")
    assert isinstance(cal, Calibrator) and cal.name == "wen2023"
    default = make_calibrator("centreline")
    assert isinstance(default, Calibrator) and default.name == "centreline" and default.oracle is False
    assert make_calibrator("wen2023-oracle").name == "wen2023-oracle"
    assert make_calibrator("wen2023", oracle=True).params.oracle
    # the loop hands Scan.instance only to calibrators that say they are oracles
    assert cal.oracle is False and make_calibrator("wen2023-oracle").oracle is True


def test_unknown_name_lists_the_known_ones():
    with pytest.raises(CalibConfigError) as exc:
        make_calibrator("foo")
    msg = str(exc.value)
    assert msg.startswith("calibrator 'foo' is not registered; known: centreline, wen2023, wen2023-oracle")
    assert "\n" not in msg and isinstance(exc.value, ValueError)


def test_unknown_parameter_names_the_key_and_the_closest_or_the_allowed_keys():
    with pytest.raises(CalibConfigError) as exc:
        make_calibrator("wen2023", ransac_iters=10)
    assert str(exc.value) == "calibrator.ransac_iters: unknown parameter; did you mean 'calibrator.ransac_iterations'?"
    with pytest.raises(CalibConfigError, match=r"calibrator\.zzz: unknown parameter; allowed: .*ransac_iterations"):
        make_calibrator("wen2023", zzz=1)


@pytest.mark.parametrize(
    "key, value, allowed",
    [
        ("ransac_iterations", 0, r"an integer in \[1, 100000\]"),
        ("ransac_iterations", 2.5, "an integer"),
        ("ransac_threshold_m", -1.0, r"a number in \[0.001, 10.0\]"),
        ("ransac_threshold_m", float("nan"), "a number"),
        ("max_tilt_deg", 90.0, r"a number in \[0.0, 89.0\]"),
        ("oracle", 1, "true or false"),
        ("min_vehicles", True, "an integer"),
    ],
)
def test_bad_values_name_key_value_and_range(key, value, allowed):
    with pytest.raises(CalibConfigError, match=rf"calibrator\.{key} = .* is not allowed; expected {allowed}"):
        make_calibrator("wen2023", **{key: value})


def test_road_model_keys_belong_to_centreline_not_to_the_paper():
    assert make_calibrator("centreline", bump_votes=3).params.bump_votes == 3
    with pytest.raises(CalibConfigError, match=r"calibrator\.bump_votes: unknown parameter"):
        make_calibrator("wen2023", bump_votes=3)
    with pytest.raises(CalibConfigError, match=r"calibrator\.bump_votes = 9 is not allowed; expected <= bump_window"):
        make_calibrator("centreline", bump_votes=9)
    with pytest.raises(CalibConfigError, match=r"calibrator\.bump_max_deg = 0\.5 is not allowed; expected > bump_dir_deg"):
        make_calibrator("centreline", bump_max_deg=0.5)


def test_overrides_apply_and_ints_pass_as_floats():
    cal = make_calibrator("wen2023", ransac_threshold_m=1, min_vehicles=5)
    assert cal.params.ransac_threshold_m == 1.0 and isinstance(cal.params.ransac_threshold_m, float)
    assert cal.params.min_vehicles == 5


def test_entry_point_group_registers_a_third_party_calibrator(tmp_path, monkeypatch):
    # a real installed-distribution layout on sys.path: METADATA + entry_points.txt + the module
    dist = tmp_path / "thirdcal-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: thirdcal\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text("[roadcal.calibrators]\nthird = thirdcal_mod:Third\n")
    (tmp_path / "thirdcal_mod.py").write_text(
        "import numpy as np\n"
        "from calib import Estimate, Diagnostics\n"
        "class Third:\n"
        "    name = 'third'\n"
        "    oracle = False\n"
        "    def __init__(self, **params):\n"
        "        self.params = params\n"
        "    def reset(self):\n"
        "        pass\n"
        "    def update(self, scan):\n"
        "        return Estimate(False, np.eye(3), 0.0, 0.0, 0.0, 0, 180.0, Diagnostics(), name='third')\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    assert "third" in available_calibrators()
    cal = make_calibrator("third", k=1)
    assert cal.params == {"k": 1} and isinstance(cal, Calibrator)
    e = cal.update(Scan(points=np.zeros((0, 3), np.float32), time=np.zeros(0, np.float32), stamp=0.0))
    assert isinstance(e, Estimate)
    sys.modules.pop("thirdcal_mod", None)


def test_calib_never_imports_the_simulator():
    import subprocess

    code = "import sys, calib; calib.make_calibrator('wen2023'); calib.make_calibrator('centreline'); print(any(m == 'sim' or m.startswith('sim.') for m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


@pytest.mark.parametrize("name", ["wen2023", "centreline"])
def test_range_limits_must_be_ordered(name):
    with pytest.raises(CalibConfigError) as exc:
        make_calibrator(name, min_range_m=50.0, max_range_m=40.0)
    assert str(exc.value) == "calibrator.min_range_m = 50.0 is not allowed; expected < max_range_m (40.0)"


def test_a_plugin_that_rejects_its_parameters_is_one_line(tmp_path, monkeypatch):
    """A third-party factory without **params: make_calibrator names it and the keys instead of a traceback."""
    dist = tmp_path / "strictcal-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: strictcal\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text("[roadcal.calibrators]\nstrict = strictcal_mod:Strict\n")
    (tmp_path / "strictcal_mod.py").write_text("class Strict:\n    def __init__(self):\n        pass\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(CalibConfigError) as exc:
        make_calibrator("strict", seed=1, k=2)
    msg = str(exc.value)
    assert msg.startswith("calibrator 'strict' rejects its parameters (seed, k): ") and "\n" not in msg
    assert "unexpected keyword argument 'seed'" in msg
    sys.modules.pop("strictcal_mod", None)
