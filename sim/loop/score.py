"""Scoring a calibrator against exact truth, per frame and over a run (DESIGN.md `metrics.csv`, `summary.json`).

Positioning error is what the calibration is for: a vehicle's observed points mapped into the road frame
with the estimate R̂ (calibrated) or with the identity (uncalibrated: the sensor assumed perfectly mounted)
are compared with the same points mapped by the true R_road_sensor. Using the same points isolates the
angle error from what the sensor can see of a vehicle.
"""

from __future__ import annotations

import csv
import io
import math
import time
from array import array
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

import numpy as np

from sim.frames import geodesic_deg

METRICS_COLUMNS = ("frame", "sim_time_s", "vehicles_fitted", "ready", "est_roll_deg", "est_pitch_deg",
                   "est_yaw_deg", "true_roll_deg", "true_pitch_deg", "true_yaw_deg", "err_deg",
                   "err_roll_deg", "err_pitch_deg", "err_yaw_deg", "faults", "calib_error")
TEXT_COLUMNS = ("faults", "calib_error")  # faults: kinds active in the frame, ";"-separated; calib_error: text
CONVERGED_DEG = 0.1  # DESIGN.md: converged once err stays at or below 0.1 degrees
MIN_POINTS_PER_VEHICLE = 20  # fewer points give a centroid too noisy to score positioning


def _fmt(x: float | str | None) -> str:
    return "" if x is None else x if isinstance(x, str) else f"{x:.6f}"


@dataclass
class MetricsWriter:
    """Appends one row per frame to metrics.csv, flushed at least every FLUSH_S seconds and at close: an
    interrupted run (Ctrl-C, SIGTERM) keeps every row, a killed one all but the last FLUSH_S seconds', and a
    reader (`tail -f`, a live plot) sees the file grow. A flush per row cost ~0.7 ms a frame in the loop:
    the write gives up the GIL, and the calibrator's thread then holds it."""

    FLUSH_S: ClassVar[float] = 0.5

    path: Path
    _file: io.TextIOWrapper = field(init=False)

    def __post_init__(self) -> None:
        self._file = open(self.path, "w", newline="", encoding="utf-8")  # noqa: SIM115 (held open, closed by close())
        self._csv = csv.writer(self._file, lineterminator="\n")
        self._csv.writerow(METRICS_COLUMNS)
        self._file.flush()
        self._flushed_s = time.monotonic()

    def write(self, row: dict) -> None:
        self._csv.writerow([row["frame"], _fmt(row["sim_time_s"]), row["vehicles_fitted"], int(row["ready"]),
                            *(_fmt(row[c]) for c in METRICS_COLUMNS[4:])])
        now = time.monotonic()
        if now - self._flushed_s >= self.FLUSH_S:
            self._file.flush()
            self._flushed_s = now

    def close(self) -> None:
        self._file.close()


def frame_row(frame: int, sim_time_s: float, est, R_true: np.ndarray, true_rpy: tuple, *, faults: str = "",
              calib_error: str = "") -> dict:
    """One metrics row: estimate against truth (est columns empty until the first ready estimate); the fault
    kinds active in the frame and the error text of a calibrator update that raised ("" for none)."""
    row = {"frame": frame, "sim_time_s": sim_time_s, "vehicles_fitted": int(est.vehicles_fitted),
           "ready": bool(est.ready), "true_roll_deg": true_rpy[0], "true_pitch_deg": true_rpy[1],
           "true_yaw_deg": true_rpy[2], "faults": faults, "calib_error": calib_error}
    if est.ready:
        est_rpy = (est.roll_deg, est.pitch_deg, est.yaw_deg)
        row.update(est_roll_deg=est_rpy[0], est_pitch_deg=est_rpy[1], est_yaw_deg=est_rpy[2],
                   err_deg=geodesic_deg(np.asarray(est.R), R_true),
                   **{f"err_{a}_deg": e - t for a, e, t in zip(("roll", "pitch", "yaw"), est_rpy, true_rpy)})
    else:
        row.update({c: None for c in METRICS_COLUMNS[4:7] + METRICS_COLUMNS[10:14]})
    return row


class RowLog(Sequence):
    """The run's metrics rows, kept compactly for the end-of-run summary: the columns the summary reads
    (frame, sim_time_s, vehicles_fitted, ready, err_deg) as typed arrays, ~33 bytes a frame instead of a
    ~1 KB dict, so a long run's memory stays flat; the last row is kept whole. Indexing rebuilds a row as a
    dict of those columns (err_deg None before the first estimate); `calib_errors` keeps (frame, text) of
    the first few failed updates and `n_calib_errors` counts them all."""

    KEPT_ERRORS = 5

    def __init__(self) -> None:
        self._frame, self._t_s, self._fitted = array("q"), array("d"), array("q")
        self._ready, self._err = array("b"), array("d")
        self.last: dict | None = None
        self.calib_errors: list[tuple[int, str]] = []
        self.n_calib_errors = 0

    def append(self, row: dict) -> None:
        self._frame.append(row["frame"])
        self._t_s.append(row["sim_time_s"])
        self._fitted.append(row["vehicles_fitted"])
        self._ready.append(bool(row["ready"]))
        self._err.append(math.nan if row["err_deg"] is None else row["err_deg"])
        if row.get("calib_error"):
            self.n_calib_errors += 1
            if len(self.calib_errors) < self.KEPT_ERRORS:
                self.calib_errors.append((row["frame"], row["calib_error"]))
        self.last = row

    def __len__(self) -> int:
        return len(self._frame)

    def __getitem__(self, i):
        if isinstance(i, slice):
            return [self[k] for k in range(*i.indices(len(self)))]
        i = range(len(self))[i]
        if i == len(self) - 1:
            return self.last
        err = self._err[i]
        return {"frame": self._frame[i], "sim_time_s": self._t_s[i], "vehicles_fitted": self._fitted[i],
                "ready": bool(self._ready[i]), "err_deg": None if math.isnan(err) else err}


def converged_after_vehicles(rows: list[dict], threshold_deg: float = CONVERGED_DEG) -> int | None:
    """Fewest fitted vehicles after which err_deg stays ≤ threshold to the end of the run (None if never)."""
    if not rows or rows[-1]["err_deg"] is None or rows[-1]["err_deg"] > threshold_deg:
        return None
    converged = rows[-1]["vehicles_fitted"]
    for row in reversed(rows):
        if row["err_deg"] is None or row["err_deg"] > threshold_deg:
            break
        converged = row["vehicles_fitted"]
    return int(converged)


class PositioningScore:
    """Running squared errors of vehicle positions in the road frame: longitudinal (X), lateral (Y), vertical (Z)."""

    def __init__(self) -> None:
        self.sq = {"calibrated": np.zeros(3), "uncalibrated": np.zeros(3)}
        self.n = 0

    def add(self, points_sensor: np.ndarray, instance: np.ndarray, R_true: np.ndarray, R_est: np.ndarray) -> None:
        """points_sensor : (n, 3) float32; instance : (n,) int32, -1 static. Centroids per vehicle, sensor frame."""
        keep = instance >= 0
        if not keep.any():
            return
        inst, pts = instance[keep], points_sensor[keep].astype(np.float64)
        counts = np.bincount(inst)
        sums = np.stack([np.bincount(inst, weights=pts[:, k], minlength=len(counts)) for k in range(3)], axis=1)
        seen = counts >= MIN_POINTS_PER_VEHICLE
        if not seen.any():
            return
        centroids = sums[seen] / counts[seen, None]
        truth = centroids @ R_true.T
        self.sq["calibrated"] += ((centroids @ R_est.T - truth) ** 2).sum(axis=0)
        self.sq["uncalibrated"] += ((centroids - truth) ** 2).sum(axis=0)
        self.n += int(seen.sum())

    def summary(self) -> dict:
        if self.n == 0:
            return {"vehicle_observations": 0}
        out: dict = {"vehicle_observations": self.n}
        for key, sq in self.sq.items():
            rmse = np.sqrt(sq / self.n)
            out[key] = {"longitudinal_rmse_m": round(float(rmse[0]), 6), "lateral_rmse_m": round(float(rmse[1]), 6),
                        "vertical_rmse_m": round(float(rmse[2]), 6)}
        return out


def reconvergence(rows: list[dict], at_s: float, threshold_deg: float = CONVERGED_DEG) -> dict | None:
    """How a calibrator answered a mount change at `at_s`: the error just before, at and at worst after it,
    and the vehicles fitted (counted from the fewest after the change, as a calibrator may restart its count)
    and seconds until err_deg stayed ≤ threshold to the end (None: never)."""
    before = [r for r in rows if r["sim_time_s"] < at_s - 1e-9]
    after = [r for r in rows if r["sim_time_s"] >= at_s - 1e-9]
    if not after:
        return None
    settled = None
    for r in reversed(after):
        if r["err_deg"] is None or r["err_deg"] > threshold_deg:
            break
        settled = r
    errs = [r["err_deg"] for r in after if r["err_deg"] is not None]
    out = {"at_s": at_s, "err_before_deg": before[-1]["err_deg"] if before else None,
           "err_at_deg": after[0]["err_deg"], "peak_err_deg": max(errs) if errs else None,
           "reconverged_after_vehicles": None, "reconverged_after_s": None}
    if settled is not None:
        upto = [r for r in after if r["frame"] <= settled["frame"]]
        out["reconverged_after_vehicles"] = settled["vehicles_fitted"] - min(r["vehicles_fitted"] for r in upto)
        out["reconverged_after_s"] = round(settled["sim_time_s"] - at_s, 6)
    return out
