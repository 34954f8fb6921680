"""Synthetic streams for the calibrator tests: SyntheticRoad scans (tools.bench_calib) fed to a calibrator,
with the truth kept beside (never given to the calibrator)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calib import make_calibrator
from tools.bench_calib import SyntheticRoad, Vehicle, Wall, traffic

# A small sensor keeps the tests fast: 48 beams × 1024 columns over ±22.5° (OS1-like FOV).
BEAMS, COLUMNS = 48, 1024


def centreline_on_flat_ground(height_m: float):
    """A centreline calibrator whose road plane is fitted (its own RANSAC) to level ground height_m below the
    sensor, for tests that hand it finished tracks."""
    from calib.centreline import Centreline

    cal = Centreline()
    g = np.mgrid[-40:40:1.0, -40:40:1.0].reshape(2, -1).T
    cal._front.ground.fit(np.column_stack([g, np.full(len(g), -height_m)]).astype(np.float32))
    return cal


def err_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """Geodesic angle of R_aᵀ R_b, degrees."""
    return float(np.degrees(np.arccos(np.clip((np.trace(R_a.T @ R_b) - 1.0) / 2.0, -1.0, 1.0))))


@dataclass
class StreamResult:
    estimates: list  # one Estimate per frame
    R_true: list  # (3, 3) truth per frame
    stamps: np.ndarray
    cal: object

    @property
    def final(self):
        return self.estimates[-1]

    def final_err_deg(self) -> float:
        return err_deg(self.final.R, self.R_true[-1])


def run_stream(rpy_deg=(4.0, 10.0, 6.0), n_vehicles=8, noise_m=0.0, seed=1, headway_s=0.7,
               two_way=False, walls=(), vehicles: list[Vehicle] | None = None, duration_s=None,
               bump_at_s=None, bump_rpy_deg=None, calibrator="centreline", beams=BEAMS, columns=COLUMNS,
               use_ring=True, on_frame=None, **params) -> StreamResult:
    rng = np.random.default_rng(seed)
    road = SyntheticRoad(rpy_deg, beams=beams, columns=columns, range_noise_m=noise_m, walls=walls, rng=rng)
    if vehicles is None:
        vehicles, t_end = traffic(n_vehicles, rng, headway_s=headway_s,
                                  two_way_lanes_y_m=(16.0, 19.5) if two_way else ())
    else:
        t_end = duration_s
    t_end = duration_s or t_end
    cal = make_calibrator(calibrator, **{"background_frames": 5, **params})
    ests, truth, stamps = [], [], []
    bumped = False
    for k in range(round(t_end * 10)):
        stamp = 0.1 * k
        if bump_at_s is not None and not bumped and stamp >= bump_at_s:
            road.set_mount(bump_rpy_deg)
            bumped = True
        scan = road.frame(stamp, vehicles)
        if not use_ring:
            scan = type(scan)(points=scan.points, time=scan.time, stamp=scan.stamp, ring=None,
                              instance=scan.instance)
        ests.append(cal.update(scan))
        if on_frame is not None:
            on_frame(k, cal, ests[-1])
        truth.append(road.R.copy())
        stamps.append(stamp)
    return StreamResult(ests, truth, np.array(stamps), cal)


def state_bytes(obj, seen=None) -> int:
    """Bytes of the numpy arrays reachable from a calibrator's attributes (containers followed)."""
    seen = set() if seen is None else seen
    if id(obj) in seen:
        return 0
    seen.add(id(obj))
    if isinstance(obj, np.ndarray):
        return obj.nbytes
    if isinstance(obj, dict):
        return sum(state_bytes(v, seen) for v in obj.values())
    if isinstance(obj, (list, tuple, set)) or type(obj).__name__ == "deque":
        return sum(state_bytes(v, seen) for v in obj)
    if hasattr(obj, "__dict__") and type(obj).__module__.startswith("calib"):
        return state_bytes(vars(obj), seen)
    return 0


__all__ = ["BEAMS", "COLUMNS", "StreamResult", "Vehicle", "Wall", "err_deg", "run_stream", "state_bytes", "traffic"]
