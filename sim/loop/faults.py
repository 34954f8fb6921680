"""Faults: what real sensors and networks do to the scans a calibrator receives (DESIGN.md, "Faults").

`FaultInjector` turns each frame's clean `calib.Scan` into a `Delivery`: the scans handed to the calibrator
(none when the frame is dropped, two when duplicated), whether the calibrator is made anew first, and the
fault kinds active in the frame (metrics.csv `faults`). Truth, scoring and the recording keep the clean
frame. `CalibratorFeeder` runs the calibrator on deliveries and survives its exceptions: a frame whose
update raises keeps the last estimate and records the error text; the loop stops after
`calibrator.max_consecutive_failures` failures in a row.

Windows: a lasting fault acts on frames whose start t satisfies at_s <= t < at_s + duration_s;
duration_s = 0 means the one frame starting at or after at_s (so do `restart` and `stamp_jump`, whose
offset then holds to the end). Random draws come from the one `faults` generator of the scenario seed, in
frame order and then event order, and only while an event is active: adding a fault leaves the other
generators (scene, LiDAR) untouched.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from calib.api import Diagnostics, Estimate, Scan
from sim.config import EventConfig

FAULT_KINDS = ("drop", "duplicate", "sector", "spurious", "nan", "stamp_jump", "restart")
NEAR_RANGE_M = (0.5, 6.0)  # spurious returns: rain drops and snow flakes within a few metres of the sensor


@dataclass(frozen=True)
class Delivery:
    """What the calibrator gets for one frame.

    scans   : 0 (dropped), 1 or 2 (duplicated) scans, in delivery order
    restart : make the calibrator anew before the first scan (as after a power cycle)
    active  : the fault kinds active in this frame, in FAULT_KINDS order (metrics.csv `faults`)
    """

    scans: tuple[Scan, ...]
    restart: bool
    active: tuple[str, ...]


def _window(ev: EventConfig, period_s: float) -> tuple[float, float]:
    """[start, end) of frame start times an event acts on (0 duration: one frame)."""
    return ev.at_s, ev.at_s + (ev.duration_s if ev.duration_s > 0 else period_s)


def _keep_points(scan: Scan, keep: np.ndarray) -> Scan:
    """The scan with only the points where `keep` (n,) bool holds, every per-point array alike."""
    sub = lambda a: None if a is None else np.asarray(a)[keep]
    return replace(scan, points=scan.points[keep], time=scan.time[keep], ring=sub(scan.ring),
                   instance=sub(scan.instance))


def in_sector(points: np.ndarray, from_deg: float, to_deg: float) -> np.ndarray:
    """(n,) bool: azimuth atan2(y, x) of points (n, 3), sensor frame, within [from_deg, to_deg) counter-clockwise."""
    az_deg = np.degrees(np.arctan2(points[:, 1], points[:, 0]))
    return (az_deg - from_deg) % 360.0 < (to_deg - from_deg) % 360.0


def near_returns(points: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Points (k, 3) float32 moved along their own beams to a range drawn uniformly in NEAR_RANGE_M: what a
    single-return sensor reports when a drop or flake in front of the target returns first."""
    r = np.linalg.norm(points, axis=1, keepdims=True)
    near = rng.uniform(*NEAR_RANGE_M, size=(len(points), 1))
    return (points / np.maximum(r, 1e-9) * near).astype(np.float32)


class FaultInjector:
    """The scenario's fault events (bumps are the mount's, not here) applied frame by frame.

    events   : the scenario's events (any kind; bumps are skipped)
    period_s : the frame period, s (1 / sensor.rate_hz)
    rng      : the `faults` generator of the scenario seed
    """

    def __init__(self, events: tuple[EventConfig, ...], period_s: float, rng: np.random.Generator) -> None:
        self.events = [ev for ev in events if ev.kind != "bump"]
        self.period_s, self.rng = period_s, rng
        self.stamp_offset_s = 0.0  # the sum of the stamp jumps so far
        self.frames_with = {kind: 0 for kind in FAULT_KINDS}  # frames each kind was active in (summary.json)

    def deliver(self, t_s: float, scan: Scan) -> Delivery:
        """The delivery of the frame starting at t_s (run time, s) whose clean scan is `scan`."""
        active: set[str] = set()
        restart, copies = False, 1
        for ev in self.events:
            start, end = _window(ev, self.period_s)
            if not start - 1e-9 <= t_s < end - 1e-9:
                continue
            if ev.kind == "restart":
                restart = True
            elif ev.kind == "stamp_jump":
                self.stamp_offset_s += ev.offset_s
            elif ev.kind == "sector":
                scan = _keep_points(scan, ~in_sector(scan.points, ev.from_deg, ev.to_deg))
            elif ev.kind == "nan":
                k = round(ev.fraction * len(scan.points))
                points = scan.points.copy()
                points[self.rng.choice(len(points), k, replace=False)] = np.nan
                scan = replace(scan, points=points)
            elif ev.kind == "spurious":
                k = round(ev.fraction * len(scan.points))
                idx = self.rng.choice(len(scan.points), k, replace=False)
                points = scan.points.copy()
                points[idx] = near_returns(points[idx], self.rng)
                instance = None if scan.instance is None else np.asarray(scan.instance).copy()
                if instance is not None:
                    instance[idx] = -1  # a drop is no vehicle
                scan = replace(scan, points=points, instance=instance)
            elif ev.kind == "drop":
                if ev.probability >= 1.0 or self.rng.random() < ev.probability:
                    copies = 0
                else:
                    continue  # this frame got through: the drop was not active in it
            elif ev.kind == "duplicate":
                copies = max(copies, 2) if copies else 0
            active.add(ev.kind)
        if self.stamp_offset_s:
            scan = replace(scan, stamp=scan.stamp + self.stamp_offset_s)
        kinds = tuple(k for k in FAULT_KINDS if k in active)
        for k in kinds:
            self.frames_with[k] += 1
        return Delivery(scans=(scan,) * copies, restart=restart, active=kinds)


def no_estimate(name: str = "") -> Estimate:
    """The estimate before a calibrator has answered (not ready, identity, 180 deg uncertainty)."""
    return Estimate(ready=False, R=np.eye(3), roll_deg=0.0, pitch_deg=0.0, yaw_deg=0.0, vehicles_fitted=0,
                    uncertainty_deg=180.0, diagnostics=Diagnostics(), name=name)


@dataclass(frozen=True)
class Outcome:
    """A frame's result on the calibrator's side.

    estimate  : the calibrator's latest estimate (the previous one when the frame was dropped or failed)
    seconds   : wall time of the updates, s
    error     : the text of the exception an update raised, "" when none did
    failures_in_a_row : consecutive frames that failed, this one included (0 when it did not fail)
    """

    estimate: Estimate
    seconds: float
    error: str
    failures_in_a_row: int


class CalibratorFeeder:
    """Hands deliveries to a calibrator made by `make()`; survives its exceptions (see the module doc)."""

    def __init__(self, make: Callable[[], object]) -> None:
        from calib.jitcache import load_cached

        self.make = make
        self.calibrator = make()
        load_cached("calib.")  # its kernels now, not over its first frames
        self.last = no_estimate(getattr(self.calibrator, "name", ""))
        self.failures_in_a_row = 0
        self.failures = 0

    def feed(self, delivery: Delivery) -> Outcome:
        t0 = time.perf_counter()
        error = ""
        if delivery.restart:
            self.calibrator = self.make()
            self.last = no_estimate(self.calibrator.name)
        try:
            for scan in delivery.scans:
                self.last = self.calibrator.update(scan)
        except Exception as exc:  # noqa: BLE001 (any calibrator error is recorded; the loop goes on)
            error = f"{type(exc).__name__}: {exc}".replace("\n", " ")
        if error:
            self.failures += 1
            self.failures_in_a_row += 1
        else:
            self.failures_in_a_row = 0
        return Outcome(self.last, time.perf_counter() - t0, error, self.failures_in_a_row)


def fault_summary(scenario, rows, injector: FaultInjector, failure: str) -> dict:
    """summary.json `faults`: frames each kind was active in, the calibrator's failures in the scored
    frames (count, the first few messages, why the run stopped), and each restart's re-convergence (as a
    bump's response). rows : sim.loop.score.RowLog"""
    from sim.loop.score import reconvergence

    return {
        "frames_with": dict(injector.frames_with),
        "calibrator_failures": rows.n_calib_errors,
        "first_errors": [{"frame": f, "error": e} for f, e in rows.calib_errors],
        "stopped": failure or None,
        "restarts": [{"at_s": ev.at_s, "response": reconvergence(rows, ev.at_s)}
                     for ev in scenario.events if ev.kind == "restart"],
    }
