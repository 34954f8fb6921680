"""results.csv: one row per cell and seed, read back from the cell's run folder (so a resumed plan's table is
the same as an uninterrupted one's).

A folder's status: `failed` when it holds error.txt, `ok` when its summary.json says complete, otherwise
`interrupted` (stopped early, or never started).
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any

from sim.stress.cells import format_value

ERROR_FILE = "error.txt"
METRIC_COLUMNS = ("err_deg", "err_roll_deg", "err_pitch_deg", "err_yaw_deg", "uncertainty_deg", "converged_after_vehicles",
                  "vehicles_fitted", "rmse_uncalibrated_m", "rmse_calibrated_m")
TAIL_COLUMNS = ("wall_s", "status", "error", "run_dir")


def columns(axes: list[str]) -> list[str]:
    return ["cell", "seed", *axes, *METRIC_COLUMNS, *TAIL_COLUMNS]


def _summary(folder: Path) -> dict | None:
    try:
        return json.loads((folder / "summary.json").read_text(encoding="utf-8"))
    except (FileNotFoundError, json.JSONDecodeError):
        return None


def is_finished(folder: Path) -> bool:
    """A complete run, nothing failed: a rerun skips it."""
    summary = _summary(folder)
    return summary is not None and summary.get("complete") is True and not (folder / ERROR_FILE).exists()


def _rmse_3d_m(pos: dict | None) -> float | None:
    """Vehicle-point position RMSE in 3-D, metres: the per-axis RMSEs share their observations."""
    if not pos:
        return None
    return math.sqrt(sum(pos[k] ** 2 for k in ("longitudinal_rmse_m", "lateral_rmse_m", "vertical_rmse_m")))


def read_row(folder: Path) -> dict[str, Any]:
    """The metrics, status and error of one run folder (None where there is no value)."""
    row: dict[str, Any] = dict.fromkeys(METRIC_COLUMNS)
    row.update(wall_s=None, error="")
    if (folder / ERROR_FILE).exists():
        row.update(status="failed", error=(folder / ERROR_FILE).read_text(encoding="utf-8").strip())
        return row
    summary = _summary(folder)
    if summary is None:
        row["status"] = "interrupted"
        return row
    row["status"] = "ok" if summary.get("complete") else "interrupted"
    final = summary.get("final")
    if final:
        row["err_deg"] = final["err_deg"]
        row["uncertainty_deg"] = final.get("uncertainty_deg")  # the calibrator's own, at the end
        for axis in ("roll", "pitch", "yaw"):  # signed est - true
            row[f"err_{axis}_deg"] = final["est"][f"{axis}_deg"] - final["true"][f"{axis}_deg"]
    pos = summary.get("positioning", {})
    row.update(converged_after_vehicles=summary.get("converged_after_vehicles"),
               vehicles_fitted=summary.get("vehicles_fitted"),
               rmse_uncalibrated_m=_rmse_3d_m(pos.get("uncalibrated")),
               rmse_calibrated_m=_rmse_3d_m(pos.get("calibrated")),
               wall_s=round(summary.get("build_s", 0.0) + summary.get("wall_s", 0.0), 3))
    return row


def _cell_text(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return f"{v:.6f}"
    return str(v)


def write_results(path: Path, axes: list[str], rows: list[dict[str, Any]]) -> None:
    """rows: dicts with cell, seed, axis values (raw), the metric and tail columns."""
    with path.open("w", newline="", encoding="utf-8") as fh:
        writer = csv.writer(fh, lineterminator="\n")
        writer.writerow(columns(axes))
        for r in rows:
            writer.writerow([r["cell"], r["seed"], *(format_value(r["values"][a]) for a in axes),
                             *(_cell_text(r[c]) for c in METRIC_COLUMNS),
                             "" if r["wall_s"] is None else f"{r['wall_s']:.3f}",
                             r["status"], r["error"], r["run_dir"]])



def passes(row: dict[str, Any], err_deg: float | None, converged_within_vehicles: int | None) -> bool:
    """Whether one run meets [pass]: it finished, has an estimate within err_deg and converged within
    that many fitted vehicles (criteria that are None are not checked)."""
    if row["status"] != "ok":
        return False
    if err_deg is not None and (row["err_deg"] is None or row["err_deg"] > err_deg):
        return False
    conv = row["converged_after_vehicles"]
    return converged_within_vehicles is None or (conv is not None and conv <= converged_within_vehicles)
