"""`roadcal calibrate INPUT`: a registered calibrator over recorded scans, without the simulator.

INPUT is a folder of PCD or KITTI `.bin` frames (calib/recorded.py reads them). Outputs, in the output folder:
- `estimates.csv`: one row per frame (`frame, file, stamp_s, points, ready, vehicles_fitted,
  est_roll_deg, est_pitch_deg, est_yaw_deg, uncertainty_deg`; est columns empty until the first estimate),
  flushed per row;
- `estimate.json`: the input, the calibrator and its parameters, frames read, `complete`, and `final`
  (roll/pitch/yaw in degrees, uncertainty_deg the calibrator's error bound (calib.api.Estimate), vehicles_fitted, `R_road_sensor` row-major; null
  when no estimate was reached);
- `recording.rrd`: the scan calibrated with the estimate, the estimated sensor axes, the raw scan under
  them (hidden at first), tracks and trajectories, and the angle series.
"""

from __future__ import annotations

import csv
import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from calib.recorded import RecordedScans

COLUMNS = (
    "frame",
    "file",
    "stamp_s",
    "points",
    "ready",
    "vehicles_fitted",
    "est_roll_deg",
    "est_pitch_deg",
    "est_yaw_deg",
    "uncertainty_deg",
)
ANGLES = ("roll", "pitch", "yaw")
SCAN_COLOR, CALIBRATED_COLOR = (170, 170, 180), (230, 60, 200)


@dataclass(frozen=True)
class CalibrateResult:
    out_dir: Path
    frames: int
    final: Any  # calib.Estimate of the last frame, or None when no frame was read
    rrd: bool  # recording.rrd written by this run


def _f(x: float) -> str:
    return f"{x:.9f}"


class _Recording:
    """recording.rrd of a calibrate run: the road frame as the estimate has it (entity `road`), the estimated
    sensor pose `road/sensor_est` with the raw scan and the calibrator's diagnostics under it, the
    calibrated scan `road/calibrated`, and `plots/{roll,pitch,yaw}`, `plots/uncertainty_deg`,
    `plots/vehicles_fitted`. Timelines `frame` (sequence) and `stamp` (seconds)."""

    def __init__(self, path: Path, recording_id: str) -> None:
        import rerun as rr

        self.rr = rr
        self.rec = rr.RecordingStream("roadcal", recording_id=recording_id, send_properties=False)
        self.rec.save(str(path), default_blueprint=_blueprint())
        self.rec.log("road", rr.ViewCoordinates.RIGHT_HAND_Z_UP, rr.TransformAxes3D(4.0), static=True)
        for a in ANGLES:
            self.rec.log(
                f"plots/{a}", rr.SeriesLines(colors=[CALIBRATED_COLOR], names=[f"{a} est"]), static=True
            )

    def frame(self, index: int, frame, est) -> None:
        from sim.loop.record import log_diagnostics

        rr, rec = self.rr, self.rec
        rec.set_time("frame", sequence=index)
        rec.set_time("stamp", duration=frame.scan.stamp)
        points = frame.scan.points
        R = np.asarray(est.R, dtype=np.float64)
        rec.log("road/sensor_est", rr.Transform3D(mat3x3=R), rr.TransformAxes3D(2.5))
        if frame.intensity is not None and len(points):
            top = max(float(np.nanpercentile(frame.intensity, 99)), 1e-6)
            grey = (np.clip(frame.intensity / top, 0.0, 1.0) ** 0.5 * 200 + 55).astype(np.uint8)
            colors = np.stack([grey, grey, grey], axis=1)
        else:
            colors = [SCAN_COLOR]
        rec.log("road/sensor_est/scan", rr.Points3D(points, colors=colors, radii=[-1.5]))
        rec.log("plots/vehicles_fitted", rr.Scalars(float(est.vehicles_fitted)))
        if not est.ready:
            return
        rec.log(
            "road/calibrated",
            rr.Points3D(
                (points @ R.T.astype(np.float32)).astype(np.float32), colors=[CALIBRATED_COLOR], radii=[-1.0]
            ),
        )
        for a in ANGLES:
            rec.log(f"plots/{a}", rr.Scalars(float(getattr(est, f"{a}_deg"))))
        rec.log("plots/uncertainty_deg", rr.Scalars(float(est.uncertainty_deg)))
        if est.diagnostics is not None:
            log_diagnostics(rec, "road/sensor_est/calib", est.diagnostics)

    def close(self) -> None:
        self.rec.flush()
        self.rec.disconnect()


def _blueprint():
    """The calibrated scan in the road frame beside the estimated angles and their uncertainty."""
    import rerun.blueprint as rrb

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(
                origin="road",
                name="road frame (estimated)",
                overrides={"road/sensor_est/scan": rrb.EntityBehavior(visible=False)},
            ),
            rrb.Vertical(
                *[rrb.TimeSeriesView(origin=f"plots/{a}", name=f"{a} (deg), estimated") for a in ANGLES],
                rrb.TimeSeriesView(origin="plots/uncertainty_deg", name="uncertainty (deg, error bound)"),
                rrb.TimeSeriesView(origin="plots/vehicles_fitted", name="vehicles fitted"),
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


def calibrate(
    scans: RecordedScans, out_dir: Path, calibrator, *, params: dict, rrd: bool = True, progress: bool = True
) -> CalibrateResult:
    """Feed every frame of `scans` to `calibrator` in order; write estimates.csv, estimate.json and (rrd)
    recording.rrd into `out_dir`. A file that cannot be read stops the run (RecordedScanError propagates)
    after what was estimated so far is written, with `complete: false`."""
    from tqdm import tqdm

    out_dir.mkdir(parents=True, exist_ok=True)
    recording = _Recording(out_dir / "recording.rrd", f"calibrate-{scans.folder.name}") if rrd else None
    est, frames, complete = None, 0, False
    bar = tqdm(
        total=len(scans),
        unit="frame",
        desc="calibrate",
        leave=False,
        disable=not (progress and sys.stderr.isatty()),
    )  # a bar on a terminal only, not in logs
    try:
        with open(out_dir / "estimates.csv", "w", newline="", encoding="utf-8") as f:
            rows = csv.writer(f, lineterminator="\n")
            rows.writerow(COLUMNS)
            for index, frame in enumerate(scans):
                est = calibrator.update(frame.scan)
                frames = index + 1
                angles = [_f(getattr(est, f"{a}_deg")) for a in ANGLES] if est.ready else ["", "", ""]
                rows.writerow(
                    [
                        index,
                        frame.path.name,
                        repr(frame.scan.stamp),
                        len(frame.scan.points),
                        int(est.ready),
                        est.vehicles_fitted,
                        *angles,
                        _f(est.uncertainty_deg) if est.ready else "",
                    ]
                )
                f.flush()
                if recording is not None:
                    recording.frame(index, frame, est)
                bar.update(1)
                bar.set_postfix(vehicles=est.vehicles_fitted)
        complete = True
    finally:
        bar.close()
        if recording is not None:
            recording.close()
        final = None
        if est is not None and est.ready:
            final = {
                "roll_deg": est.roll_deg,
                "pitch_deg": est.pitch_deg,
                "yaw_deg": est.yaw_deg,
                "uncertainty_deg": est.uncertainty_deg,
                "vehicles_fitted": est.vehicles_fitted,
                "R_road_sensor": np.asarray(est.R).tolist(),
            }
        summary = {
            "input": str(scans.folder.resolve()),
            "stamps": scans.stamps_from,
            "calibrator": calibrator.name,
            "params": params,
            "frames": frames,
            "files": len(scans),
            "complete": complete,
            "final": final,
        }
        (out_dir / "estimate.json").write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
    return CalibrateResult(out_dir=out_dir, frames=frames, final=est, rrd=rrd)


def describe(result: CalibrateResult) -> str:
    """What `roadcal calibrate` prints: the estimate with its uncertainty, and where the outputs are."""
    est = result.final
    lines = []
    if est is None or not est.ready:
        fitted = 0 if est is None else est.vehicles_fitted
        lines.append(f"no estimate after {result.frames} frames ({fitted} vehicles fitted; too few)")
    else:
        lines.append(
            f"estimate after {result.frames} frames, {est.vehicles_fitted} vehicles fitted "
            "(R_road_sensor, Euler Z-Y-X):"
        )
        lines.append(
            "  "
            + "  ".join(f"{a} {getattr(est, f'{a}_deg'):+.4f}" for a in ANGLES)
            + f" deg, uncertainty {est.uncertainty_deg:.4f} deg (bound on the rotation angle's error)"
        )
    lines.append(
        f"outputs in {result.out_dir}: estimates.csv, estimate.json"
        + (", recording.rrd" if result.rrd else "")
    )
    return "\n".join(lines)
