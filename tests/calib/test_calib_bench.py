"""`roadcal bench calib` runs and reports its figures (tiny run: the timing itself is not asserted)."""

from __future__ import annotations

import json

from tools.bench_calib import main


def test_bench_json_has_the_contract_fields(capsys):
    assert main(["--frames", "2", "--json", "--case", "os1-64-1024x10-20veh"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["bench"] == "calib" and out["case"] == "os1-64-1024x10-20veh"
    for key in ("ratio", "fps", "baseline_fps"):
        assert out[key] > 0
    case = out["cases"][0]
    assert case["points_per_frame"] == 65536 and case["vehicles_in_view"] >= 10
    # the ratio is the project's time over the baseline's, measured in the same run
    assert abs(out["ratio"] - out["baseline_fps"] / out["fps"]) < 1e-9
