"""`roadcal bench calib`: frames per second of the calibrator's `update` on OS1-128 2048×10 frames
(262,144 rays, ~40 moving vehicles), one core, against a plain numpy pass over the same points in the
same run (one range-image comparison: range, azimuth, column, compare with a background image), the two
timed in turn frame by frame.

The headline frames are the simulator's (`sim-…` cases: the loop bench's busy scenario — OS1-128 2048×10
over a 3+3-lane two-way road at 4000 veh/h per direction, real SUMO traffic, the Embree scan with noise),
generated before the timing. The other cases come from a small analytic range-image model
(`SyntheticRoad`: a tilted ground plane, optional walls, box vehicles moving along the road, per-firing
time, range noise) that the calibrator's tests build their scans with too.

    python -m tools.bench_calib [--frames N] [--json] [--case NAME]
    ROADCAL_PROFILE=1 python -m tools.bench_calib   # also print a cProfile of update (not timed)
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import dataclass

if "numpy" not in sys.modules:  # one core: BLAS threads must be fixed before numpy loads
    for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(_var, "1")

import numpy as np
from scipy.spatial.transform import Rotation

from calib.api import Scan


# -- synthetic scans -------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Vehicle:
    """A box vehicle in the road frame (origin at the sensor, road surface at z = -height)."""

    x0_m: float  # centre along road X at t = 0
    y_m: float  # centre across (road Y, left of travel)
    speed_mps: float  # along +X (negative: the other direction)
    length_m: float = 4.5
    width_m: float = 1.8
    height_m: float = 1.5
    lane_change_at_s: float | None = None  # start of a lateral move of lane_change_dy_m
    lane_change_dy_m: float = 3.5
    lane_change_s: float = 3.0

    def centre(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(x, y) of the centre at times t (s), road frame, metres."""
        x = self.x0_m + self.speed_mps * t
        y = np.full_like(t, self.y_m)
        if self.lane_change_at_s is not None:
            s = np.clip((t - self.lane_change_at_s) / self.lane_change_s, 0.0, 1.0)
            y = y + self.lane_change_dy_m * (0.5 - 0.5 * np.cos(np.pi * s))
        return x, y


@dataclass(frozen=True)
class Wall:
    """A vertical wall y = y_m (road frame) from x_min_m to x_max_m, height_m above the road."""

    y_m: float
    height_m: float = 4.0
    x_min_m: float = -200.0
    x_max_m: float = 200.0


class SyntheticRoad:
    """Scans of a spinning LiDAR mounted `height_m` above a planar road with mis-mount (roll, pitch, yaw).

    Beams evenly spread over fov_deg, `columns` azimuth steps per revolution (column c fires at
    c / (columns · rate_hz) s), range noise along each ray. R_road_sensor = Rz(yaw) Ry(pitch) Rx(roll).
    """

    def __init__(self, rpy_deg=(0.0, 0.0, 0.0), height_m=6.0, beams=32, columns=512, fov_deg=(-22.5, 22.5),
                 rate_hz=10.0, range_noise_m=0.0, max_range_m=120.0, walls: tuple[Wall, ...] = (),
                 rng: np.random.Generator | None = None, keep_misses: bool = False):
        self.set_mount(rpy_deg)
        self.height_m, self.rate_hz, self.noise = height_m, rate_hz, range_noise_m
        self.max_range_m, self.walls = max_range_m, walls
        self.keep_misses = keep_misses  # emit every ray, no-returns as (0, 0, 0) like a real sensor
        self.beams, self.columns = beams, columns
        self.rng = rng if rng is not None else np.random.default_rng(0)
        el = np.radians(np.linspace(fov_deg[0], fov_deg[1], beams))
        az = 2 * np.pi * np.arange(columns) / columns
        E, A = np.meshgrid(el, az, indexing="ij")  # (beams, columns)
        self.dirs_sensor = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1).reshape(-1, 3)
        self.ring = np.repeat(np.arange(beams), columns)
        self.col = np.tile(np.arange(columns), beams)
        self.t_rel = self.col / (columns * rate_hz)

    def set_mount(self, rpy_deg) -> None:
        roll, pitch, yaw = rpy_deg
        self.R = Rotation.from_euler("ZYX", [yaw, pitch, roll], degrees=True).as_matrix()
        self._static = None  # (ray directions in the road frame, static ranges), per mount

    def frame(self, stamp: float, vehicles: list[Vehicle]) -> dict:
        """One revolution starting at `stamp`: a Scan with points (n, 3) float32 sensor frame, time (n,)
        float32, ring (n,) int32 and the true instance (n,) int32 (-1 static; read only by the oracle)."""
        if self._static is None:
            self._static = self._cast_static()
        d, r = self._static[0], self._static[1].copy()
        h = self.height_m
        inst = np.full(r.shape, -1, np.int32)
        t_abs = stamp + self.t_rel
        t_mid = stamp + 0.5 / self.rate_hz
        for k, v in enumerate(vehicles):
            sel = self._columns_of(v, t_mid)
            if sel is None:
                continue
            dd, tt = d[sel], t_abs[sel]
            cx, cy = v.centre(tt)
            lo = np.stack([cx - v.length_m / 2, cy - v.width_m / 2, np.full_like(cx, -h)], -1)
            hi = np.stack([cx + v.length_m / 2, cy + v.width_m / 2, np.full_like(cx, -h + v.height_m)], -1)
            with np.errstate(divide="ignore", invalid="ignore"):
                inv = 1.0 / dd
                t0, t1 = lo * inv, hi * inv
            tn = np.nanmax(np.minimum(t0, t1), axis=1)
            tf = np.nanmin(np.maximum(t0, t1), axis=1)
            hit = (tn <= tf) & (tn > 0) & (tn < r[sel])
            idx = sel[hit]
            r[idx] = tn[hit]
            inst[idx] = k
        if self.noise:
            hit = np.isfinite(r)
            r[hit] += self.rng.normal(0.0, self.noise, int(np.count_nonzero(hit)))
        ok = np.isfinite(r) & (r < self.max_range_m) & (r > 0)
        if self.keep_misses:
            r = np.where(ok, r, 0.0)
            ok = np.ones(r.shape, bool)
        pts = (self.dirs_sensor[ok] * r[ok, None]).astype(np.float32)
        return Scan(points=pts, time=self.t_rel[ok].astype(np.float32), stamp=float(stamp),
                    ring=self.ring[ok].astype(np.int32), instance=inst[ok])

    def _cast_static(self) -> tuple[np.ndarray, np.ndarray]:
        """Road-frame ray directions (rays, 3) and ranges to the road and walls (rays,), inf for none."""
        d = self.dirs_sensor @ self.R.T
        h = self.height_m
        with np.errstate(divide="ignore", invalid="ignore"):
            r = np.where(d[:, 2] < 0, -h / d[:, 2], np.inf)
        for w in self.walls:
            with np.errstate(divide="ignore", invalid="ignore"):
                tw = w.y_m / d[:, 1]
            x, z = tw * d[:, 0], tw * d[:, 2]
            hit = (tw > 0) & (z >= -h) & (z <= -h + w.height_m) & (x >= w.x_min_m) & (x <= w.x_max_m)
            r = np.where(hit & (tw < r), tw, r)
        return d, r

    def _columns_of(self, v: Vehicle, t_mid: float) -> np.ndarray | None:
        """Ray indices whose column can see vehicle v during this revolution (its footprint ± motion)."""
        cx, cy = v.centre(np.array([t_mid]))
        if abs(cx[0]) > self.max_range_m + 20.0:
            return None
        reach = abs(v.speed_mps) / self.rate_hz + v.length_m
        xs = cx[0] + np.array([-1, 1]) * (reach / 2 + v.length_m / 2)
        ys = cy[0] + np.array([-1, 1]) * (v.width_m / 2 + 0.5) + np.array([-v.lane_change_dy_m, v.lane_change_dy_m]) * (v.lane_change_at_s is not None)
        zs = np.array([-self.height_m, -self.height_m + v.height_m])
        corners = np.stack(np.meshgrid(xs, ys, zs, indexing="ij"), -1).reshape(-1, 3)
        if np.min(np.hypot(corners[:, 0], corners[:, 1])) > self.max_range_m:
            return None
        cs = corners @ self.R  # sensor frame (R^T p)
        az = np.arctan2(cs[:, 1], cs[:, 0])
        ref = az[0]
        rel = (az - ref + np.pi) % (2 * np.pi) - np.pi
        step = 2 * np.pi / self.columns
        c0 = int(np.floor((ref + rel.min()) / step)) - 1
        c1 = int(np.ceil((ref + rel.max()) / step)) + 1
        cols = np.arange(c0, c1 + 1) % self.columns
        if cols.size >= self.columns:
            cols = np.arange(self.columns)
        return (np.arange(self.beams)[:, None] * self.columns + cols[None, :]).reshape(-1)


def traffic(n: int, rng: np.random.Generator, lanes_y_m=(4.0, 7.5, 11.0), speed_mps=(25.0, 30.0),
            headway_s=1.0, view_m=80.0, two_way_lanes_y_m=(), t0_s=0.0) -> tuple[list[Vehicle], float]:
    """n vehicles entering the view (x = ∓view_m) one per headway on random lanes, the first at t0_s
    (negative: the road is already busy at t = 0). Returns (vehicles, the time by which all have left
    the view, s). Lanes in two_way_lanes_y_m drive towards -X."""
    all_lanes = [(y, 1.0) for y in lanes_y_m] + [(y, -1.0) for y in two_way_lanes_y_m]
    out = []
    for i in range(n):
        y, sign = all_lanes[int(rng.integers(len(all_lanes)))]
        v = float(rng.uniform(*speed_mps))
        t_in = t0_s + i * headway_s + float(rng.uniform(0, 0.3 * headway_s))
        out.append(Vehicle(x0_m=sign * (-view_m - v * t_in), y_m=y, speed_mps=sign * v,
                           length_m=float(rng.uniform(4.0, 5.0)), width_m=float(rng.uniform(1.7, 2.0))))
    return out, t0_s + n * headway_s + 2 * view_m / speed_mps[0] + 1.0


# -- the benchmark ---------------------------------------------------------------------------------------
CASES = {
    # name: (beams, columns, vehicles in the stream, headway s); None: frames from the simulator
    "sim-os1-128-2048x10-40veh": None,
    "os1-128-2048x10-40veh": (128, 2048, 300, 0.2),
    "os1-64-1024x10-20veh": (64, 1024, 150, 0.4),
}
HEADLINE = "sim-os1-128-2048x10-40veh"
_MARGIN_M = 0.3


def baseline_pass(points: np.ndarray, ring: np.ndarray, background: np.ndarray) -> np.ndarray:
    """The plain numpy floor: one range-image comparison of every point against a background image.
    points (n, 3) float32, ring (n,) int, background (beams, columns) float32 → foreground (n,) bool."""
    r = np.sqrt(np.einsum("ij,ij->i", points, points))
    az = np.arctan2(points[:, 1], points[:, 0])
    columns = background.shape[1]
    col = np.rint(az * (columns / (2 * np.pi))).astype(np.int64) % columns
    return r < background[ring, col] - _MARGIN_M


def simulated_scans(n: int) -> tuple[list[Scan], int, int]:
    """n consecutive frames of the loop bench's busy OS1-128 scenario, as the loop hands them to a
    calibrator (instance kept for counting vehicles only). Returns (scans, beams, columns)."""
    from sim.loop.run import build_world, seeds
    from sim.world.traffic import TrafficSim
    from tools.bench_loop import busy_scenario

    scenario = busy_scenario(duration_s=n / 10.0)
    world = build_world(scenario, seeds(scenario.seed))
    scans = []
    with TrafficSim(scenario, world.network, seed=scenario.seed) as traffic_sim:
        after = traffic_sim.states()
        for k in range(n):
            before, after = after, traffic_sim.step()
            f = world.lidar.scan(before.time_s, world.mount.R_road_sensor(0.1 * k), before, after)
            scans.append(Scan(points=f.points_sensor, time=f.time_s, stamp=0.1 * k, ring=f.ring,
                              instance=f.instance))
    world.lidar.close()
    return scans, world.lidar.beams, world.lidar.columns


def run_case(name: str, frames: int, seed: int = 7, calibrator: str | None = None) -> dict:
    from calib import make_calibrator
    from sim.config import CalibratorConfig

    calibrator = calibrator or CalibratorConfig().name  # the default calibrator unless named
    cal = make_calibrator(calibrator)
    warm = cal.params.background_frames + 2
    if CASES[name] is None:
        scans, beams, columns = simulated_scans(warm + frames)
    else:
        beams, columns, n_veh, headway = CASES[name]
        rng = np.random.default_rng(seed)
        road = SyntheticRoad((1.5, 4.0, 8.0), beams=beams, columns=columns, range_noise_m=0.03,
                             walls=(Wall(-4.0, 2.0),), rng=rng, keep_misses=True)
        vehicles, _ = traffic(n_veh, rng, two_way_lanes_y_m=(16.0, 19.5), headway_s=headway, t0_s=-8.0)
        scans = [road.frame(0.1 * k, vehicles) for k in range(warm + frames)]
    for scan in scans[:warm]:  # learning the background is not the steady state
        cal.update(scan)
    bg = np.full((beams, columns), np.inf, np.float32)
    # the two interleaved frame by frame, so that a busy machine slows both alike; the baseline takes the
    # frame half the stream away, not yet in cache, as the calibrator's is
    timed = scans[warm:]
    t_cal = t_base = 0.0
    for k, scan in enumerate(timed):
        t0 = time.perf_counter()
        est = cal.update(scan)
        t1 = time.perf_counter()
        other = timed[(k + frames // 2) % frames]
        baseline_pass(other.points, other.ring, bg)
        t2 = time.perf_counter()
        t_cal += t1 - t0
        t_base += t2 - t1
    t_cal, t_base = t_cal / frames, t_base / frames
    in_view = [int(np.unique(s.instance[s.instance >= 0]).size) for s in scans[warm:]]
    if os.environ.get("ROADCAL_PROFILE"):
        import cProfile
        import pstats

        cal.reset()
        for scan in scans[:warm]:
            cal.update(scan)
        prof = cProfile.Profile()
        prof.enable()
        for scan in scans[warm:]:
            cal.update(scan)
        prof.disable()
        pstats.Stats(prof).sort_stats("tottime").print_stats(18)
    return {
        "case": name,
        "calibrator": calibrator,
        "points_per_frame": int(np.mean([s.points.shape[0] for s in scans[warm:]])),
        "rays_per_frame": beams * columns,
        "vehicles_in_view": float(np.mean(in_view)),
        "frames": frames,
        "fps": 1.0 / t_cal,
        "baseline_fps": 1.0 / t_base,
        "ratio": t_cal / t_base,
        "ms_per_frame": 1e3 * t_cal,
        "clusters_last_frame": est.diagnostics.n_clusters,
    }


def get_options(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="roadcal bench calib", description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=30, help="timed frames per case (default 30)")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--case", choices=sorted(CASES), action="append", help="only these cases")
    ap.add_argument("--calibrator", help="a registered calibrator (default: calibrator.name's default)")
    args = ap.parse_args(argv)
    if args.frames < 1:
        ap.error(f"--frames {args.frames}: must be >= 1")
    return args


def main(argv: list[str] | None = None) -> int:
    args = get_options(argv)
    pinned = hasattr(os, "sched_setaffinity")
    if pinned:  # one core, as the headline case says (restored afterwards)
        cpus = os.sched_getaffinity(0)
        os.sched_setaffinity(0, {min(cpus)})
    try:
        names = args.case or [HEADLINE, *[c for c in CASES if c != HEADLINE]]
        cases = [run_case(n, args.frames, calibrator=args.calibrator) for n in names]
    finally:
        if pinned:
            os.sched_setaffinity(0, cpus)
    head = next((c for c in cases if c["case"] == HEADLINE), cases[0])
    if args.json:
        print(json.dumps({"bench": "calib", "calibrator": head["calibrator"], "case": head["case"], "ratio": head["ratio"], "fps": head["fps"],
                          "baseline_fps": head["baseline_fps"], "cases": cases}))
    else:
        for c in cases:
            print(f"{c['case']}: {c['points_per_frame']} points, {c['vehicles_in_view']:.0f} vehicles in view; "
                  f"update {c['fps']:.1f} frames/s ({c['ms_per_frame']:.1f} ms), baseline "
                  f"{c['baseline_fps']:.1f} frames/s, ratio {c['ratio']:.2f} (one core)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
