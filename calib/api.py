"""The calibrator contract: what a calibrator is given (`Scan`), what it returns (`Estimate`), the
`Calibrator` protocol and the one error type of bad configuration (`CalibConfigError`).

Frames and angles follow DESIGN.md: `R` is R_road_sensor (p_road = R p_sensor), Euler intrinsic Z-Y-X,
R = Rz(yaw) Ry(pitch) Rx(roll); the rows of R are the road axes X, Y, Z in sensor coordinates.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np


class CalibConfigError(ValueError):
    """A calibrator name, parameter key or parameter value is not allowed (one-line message)."""


@dataclass(frozen=True)
class Scan:
    """One LiDAR frame, everything in the sensor frame.

    points   : (n, 3) float32, sensor frame, metres (NaN/Inf rows are dropped and counted)
    time     : (n,) float32, seconds since the frame's first firing
    stamp    : float, the frame's start time, seconds (must not go backwards)
    ring     : optional (n,) int, beam index; without it beams are found from the elevation
    instance : optional (n,) int, vehicle index, -1 static — read ONLY by the oracle mode (ablation)
    """

    points: np.ndarray
    time: np.ndarray
    stamp: float
    ring: np.ndarray | None = None
    instance: np.ndarray | None = None

    def __post_init__(self) -> None:
        check_scan(self)


MAX_RINGS = 1024  # beyond any rotating LiDAR (128 beams today); a larger index is corrupt input


def check_scan(scan: Scan) -> None:
    """Raise ValueError, naming the field, for a Scan no calibrator can read: shapes, numeric dtypes, a
    finite number as stamp, ring (and instance) integer indices. Non-finite points are not an error here
    (calibrators drop and count them); time going backwards is checked by the calibrator, which knows the last."""
    pts = np.asarray(scan.points)
    if pts.dtype.kind not in "biuf" or pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"Scan.points must be a numeric array of shape (n, 3), got {pts.dtype} {pts.shape}")
    n = pts.shape[0]
    t = np.asarray(scan.time)
    if t.dtype.kind not in "biuf" or t.shape != (n,):
        raise ValueError(f"Scan.time must be a numeric array of shape ({n},), got {t.dtype} {t.shape}")
    if isinstance(scan.stamp, bool) or not isinstance(scan.stamp, (int, float, np.integer, np.floating)) \
            or not math.isfinite(scan.stamp):
        raise ValueError(f"Scan.stamp must be a finite number of seconds, got {scan.stamp!r}")
    for name, arr in (("ring", scan.ring), ("instance", scan.instance)):
        if arr is None:
            continue
        a = np.asarray(arr)
        if a.shape != (n,) or a.dtype.kind not in "iu":
            raise ValueError(f"Scan.{name} must be an integer array of shape ({n},), got {a.dtype} {a.shape}")
    if scan.ring is not None and n and not (0 <= int(np.min(scan.ring)) and int(np.max(scan.ring)) < MAX_RINGS):
        raise ValueError(f"Scan.ring must lie in [0, {MAX_RINGS}), got [{int(np.min(scan.ring))}, "
                         f"{int(np.max(scan.ring))}]")


@dataclass(frozen=True)
class Diagnostics:
    """What a recorder can draw for one frame; all geometry in the sensor frame, metres.

    ground_normal      : (3,) float64 unit normal of the road plane (n·p + d = 0), or None before the first fit
    ground_d           : float, plane offset, metres (nan-free; 0.0 before the first fit)
    ground_inliers     : (k, 3) float32, a subsample (<= max_diag_points) of the last fit's inliers
    foreground         : (f, 3) float32, a subsample of this frame's foreground points
    track_ids          : (t,) int64, ids of the confirmed live tracks
    track_positions    : (t, 3) float64, their filtered positions (the tracked point, on the road plane)
    trajectories       : the last few finished RTS-smoothed trajectories, each (m, 3) float64
    directions         : (v, 3) float64, the last few per-vehicle unit travel directions (folded)
    events             : flags raised in this frame, e.g. "mount change detected", "background relearn"
    dropped_points     : non-finite or out-of-range points dropped from this scan
    n_points, n_foreground, n_clusters : counts of this frame
    background_ready   : the static background model is learned
    """

    ground_normal: np.ndarray | None = None
    ground_d: float = 0.0
    ground_inliers: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.float32))
    foreground: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.float32))
    track_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    track_positions: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    trajectories: tuple[np.ndarray, ...] = ()
    directions: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    events: tuple[str, ...] = ()
    dropped_points: int = 0
    n_points: int = 0
    n_foreground: int = 0
    n_clusters: int = 0
    background_ready: bool = False


@dataclass(frozen=True)
class Estimate:
    """The calibrator's answer after a frame.

    ready           : enough evidence (ground plane + min_vehicles directions) for a trustworthy estimate
    R               : (3, 3) float64 R_road_sensor; identity before the first estimate (never NaN)
    roll_deg, pitch_deg, yaw_deg : Euler angles of R, Z-Y-X intrinsic, degrees
    vehicles_fitted : vehicles whose direction was accepted since the start (or the last mount change)
    uncertainty_deg : the calibrator's bound on the rotation-angle error of R, degrees (180.0 before the
                      first estimate); centreline: the error stays below it in ~90 % of the shipped
                      stress plans' cells; wen2023: the 1-sigma of its direction statistics
    oracle          : True when detections came from ground-truth instance labels (ablation only)
    """

    ready: bool
    R: np.ndarray
    roll_deg: float
    pitch_deg: float
    yaw_deg: float
    vehicles_fitted: int
    uncertainty_deg: float
    diagnostics: Diagnostics
    name: str = ""
    oracle: bool = False
    stamp: float = 0.0


@runtime_checkable
class Calibrator(Protocol):
    """An online calibrator: one `update` per frame, in time order. `oracle` says whether it reads
    Scan.instance (true detections, ablation only); the loop hands instances to no other."""

    name: str
    oracle: bool  # True: reads Scan.instance (true detections, ablation only); the loop passes it to no other

    def update(self, scan: Scan) -> Estimate: ...

    def reset(self) -> None: ...
