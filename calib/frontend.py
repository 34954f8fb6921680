"""The stages every calibrator shares, from a raw scan to finished vehicle tracks.

Per frame: clean → range image → background/foreground → road plane (every few frames) → clusters →
tracked points → tracks; finished tracks come out RTS-smoothed (calib.tracking). What a calibrator makes
of the tracks (its direction statistics, its road model) is its own; it hands its current in-plane
travel direction back in, which aligns the clustering voxels and picks the near-side tracked point.

The per-point passes are numba kernels (here and in calib.background, .rangeimage, .detection, .ground):
compiled on first use and cached beside the sources (`cache=True`), releasing the GIL while they run (the
loop scans and scores on other threads meanwhile), and bit-identical to the numpy they replaced.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from calib.api import Diagnostics, Scan
from calib.background import RangeBackground
from calib.detection import Detections, cluster_points, describe_clusters
from calib.frame import cross3
from calib.ground import GroundModel
from calib.params import Wen2023Params
from calib.rangeimage import BeamTable, ColumnModel, azimuth_rad, column_spacing_rad, pixel_index
from calib.tracking import FinishedTrack, Tracker

_MIN_VEHICLE_HEIGHT_M = 0.4  # a cluster whose top is lower is road-surface noise, not a vehicle
RELEARN = "background relearn"
# the road plane needs this many background points; where fewer lie within ground_max_range_m (a VLP-16
# Hi-Res 12 m up: its lowest beam, at -10°, meets the ground 68 m out, and 73 points of pole and clutter
# lie within 60 m), the nearest this many are used, however far
GROUND_MIN_POINTS = 1000


@dataclass
class FrameResult:
    """What the shared stages made of one frame.

    finished     : tracks that ended in this frame, smoothed
    ground_jumped: the road plane jumped (two disagreeing RANSAC fits in a row): the mount moved
    fg_points    : (f, 3) float32 foreground points of this frame (sensor frame, metres)
    """

    stamp: float
    finished: list[FinishedTrack]
    events: list[str]
    ground_jumped: bool
    dropped: int
    n_points: int
    fg_points: np.ndarray
    n_clusters: int
    background_ready: bool
    ground_points: np.ndarray | None = None  # (k, 3) float64 background points of this frame's plane fit


class Frontend:
    """Background, road plane and tracker of one stream; `step` once per frame, in time order."""

    def __init__(self, params: Wen2023Params) -> None:
        self.params = params
        self.reset()

    def reset(self) -> None:
        p = self.params
        self.rng = np.random.default_rng(p.seed)
        self.ground = GroundModel(p.ransac_iterations, p.ransac_threshold_m, p.max_tilt_deg, p.ground_jump_deg,
                                  self.rng)
        self.tracker = Tracker(p)
        self._beams: BeamTable | None = None
        self._columns: ColumnModel | None = None
        self._background: RangeBackground | None = None
        self._n_rings = 0
        self._last_stamp: float | None = None
        self._frame = 0
        self.dropped_total = 0

    # -- input ------------------------------------------------------------------------------------------
    def _clean(self, scan: Scan):
        pts = np.asarray(scan.points)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"Scan.points must have shape (n, 3), got {pts.shape}")
        n = pts.shape[0]
        t = np.asarray(scan.time)
        if t.shape != (n,):
            raise ValueError(f"Scan.time must have shape ({n},), got {t.shape}")
        for name, arr in (("ring", scan.ring), ("instance", scan.instance)):
            if arr is not None and np.shape(arr) != (n,):
                raise ValueError(f"Scan.{name} must have shape ({n},), got {np.shape(arr)}")
        stamp = float(scan.stamp)
        if not math.isfinite(stamp):
            raise ValueError(f"Scan.stamp must be finite, got {scan.stamp!r}")
        if self._last_stamp is not None and stamp < self._last_stamp:
            raise ValueError(
                f"Scan.stamp {stamp:.6f} s is before the previous frame's {self._last_stamp:.6f} s; "
                "timestamps must not go backwards (call reset() to start a new stream)"
            )
        if self.params.oracle and scan.instance is None:
            raise ValueError("the oracle calibrator needs Scan.instance (vehicle index per point, -1 static)")
        pts = np.ascontiguousarray(pts, np.float32)
        t = np.ascontiguousarray(t, np.float32)
        p = self.params
        r2, keep, n_keep = _range_sq_kept(pts, t, np.float32(p.min_range_m**2), np.float32(p.max_range_m**2))
        ring = None if scan.ring is None else np.asarray(scan.ring)
        inst = None if scan.instance is None else np.asarray(scan.instance)
        if n_keep < n:
            pts, t, r2 = pts[keep], t[keep], r2[keep]
            ring = None if ring is None else ring[keep]
            inst = None if inst is None else inst[keep]
        return pts, t, stamp, ring, inst, r2, n - pts.shape[0]

    # -- background -------------------------------------------------------------------------------------
    def _pixels(self, pts: np.ndarray, rng_m: np.ndarray, ring: np.ndarray | None):
        """(flat pixel index (n,) int64, -1 outside the image; ring (n,) int64) of each point."""
        if self._columns is None:  # first frame: learn the image geometry
            sin_el = pts[:, 2] / rng_m
            az = azimuth_rad(pts[:, 0], pts[:, 1])
            if ring is None:
                self._beams = BeamTable(sin_el)
                self._n_rings = self._beams.n_beams
            else:
                self._n_rings = int(ring.max()) + 1
            rr = self._beams.ring(sin_el) if ring is None else ring.astype(np.int64)
            cols = self.params.azimuth_bins or round(2 * np.pi / column_spacing_rad(az, rr))
            self._columns = ColumnModel(max(cols, 8), self._n_rings)
            self._columns.learn(az, rr)
            p = self.params
            self._background = RangeBackground(self._n_rings, self._columns.columns, p.background_frames,
                                               p.background_margin_m, p.background_change_fraction)
        return pixel_index(pts, rng_m, ring, self._beams, self._columns, self._n_rings)

    def mount_changed(self, ground_too: bool) -> None:
        """Drop live tracks (their data straddle the change) and relearn the background."""
        self.tracker.clear()
        if ground_too:
            self.ground.reset()
        if self._background is not None:
            self._background.relearn()

    def in_plane(self, x: np.ndarray | None) -> np.ndarray | None:
        """(3,) unit x projected onto the current road plane, or None without x or plane."""
        n = self.ground.normal
        if x is None or n is None:
            return None
        u = x - (x @ n) * n
        return u / np.linalg.norm(u)

    # -- the step ---------------------------------------------------------------------------------------
    def step(self, scan: Scan, x_now: np.ndarray | None, gen: int = 0, heading=None,
             straight: bool = False) -> FrameResult:
        """One frame: the shared stages. x_now : (3,) the calibrator's current travel direction (sensor
        frame) or None; gen : its generation, passed on to the tracks started now; heading : optional
        callable giving the travel direction at given positions, straight : the road is known straight
        (calib.detection.describe_clusters)."""
        p = self.params
        pts, t_rel, stamp, ring, inst, r2, dropped = self._clean(scan)
        self._last_stamp = stamp
        self.dropped_total += dropped
        events: list[str] = []
        fg = labels = rings = pixel = None
        bg_ready = False
        jumped = False
        ground_points = None
        n = pts.shape[0]
        # 1. foreground: truth labels (oracle) or the learned static background
        if n and p.oracle:
            fg = inst >= 0
            labels = inst[fg].astype(np.int64)
            if ring is not None:
                rings = ring.astype(np.int64)
                self._n_rings = max(self._n_rings, int(rings.max()) + 1)
            bg_ready = True
        elif n:
            rng_m = np.sqrt(r2)
            pixel, rings = self._pixels(pts, rng_m, ring)
            fg, scene_moved = self._background.classify(pixel, rng_m)
            if scene_moved:
                events.append(RELEARN)
                self._background.relearn()
                self.tracker.clear()
                fg = None
            bg_ready = self._background.ready
        # 2. road plane, every few frames, on background points
        if n and (self.ground.normal is None or self._frame % p.ground_every_n_frames == 0 or RELEARN in events):
            near = r2 <= p.ground_max_range_m**2
            cand = np.flatnonzero(near if fg is None else near & ~fg)  # indices: a mask copy of ~10^5 rows is slow
            if cand.size < GROUND_MIN_POINTS:
                bg = np.arange(r2.size) if fg is None else np.flatnonzero(~fg)
                if bg.size > GROUND_MIN_POINTS:
                    bg = bg[np.argpartition(r2[bg], GROUND_MIN_POINTS - 1)[:GROUND_MIN_POINTS]]
                cand = np.sort(bg)
            if cand.size > p.ransac_points:
                cand = cand[self.rng.choice(cand.size, p.ransac_points, replace=False)]
            ground_points = np.take(pts, cand, axis=0).astype(np.float64)
            if self.ground.fit(ground_points):
                jumped = True
                self.mount_changed(ground_too=False)
                fg = None
        # 3. detection: clusters → one tracked point each
        dets = Detections.empty()
        u = self.in_plane(x_now)
        normal = self.ground.normal
        fg_pts = np.zeros((0, 3), np.float32)
        if fg is not None and normal is not None:
            fg_idx = np.flatnonzero(fg)
            fg_pts = np.take(pts, fg_idx, axis=0)
            if labels is None:
                axes = None if u is None else np.vstack([u, cross3(normal, u), normal])
                labels = cluster_points(fg_pts, p.cluster_voxel_m, axes, p.cluster_along_voxel_m)
            dets = describe_clusters(fg_pts, t_rel[fg_idx], labels, normal, self.ground.d, u,
                                     p.cluster_min_points, p.cluster_max_extent_m, _MIN_VEHICLE_HEIGHT_M,
                                     None if rings is None else rings[fg_idx], self._n_rings, p.side_band_m,
                                     heading if u is not None else None, straight, p.occlusion_cut,
                                     (self._background.ranges, pixel[fg_idx]) if p.occlusion_cut and pixel is not None
                                     else None)
        # 4. tracking
        finished = self.tracker.step(dets, stamp, u, gen) if fg is not None else []
        self._frame += 1
        return FrameResult(stamp, finished, events, jumped, dropped, n, fg_pts, dets.count, bg_ready, ground_points)

    def diagnostics(self, fr: FrameResult, events: list[str], trajectories, directions) -> Diagnostics:
        """The frame's Diagnostics (subsampled to max_diag_points)."""
        m = self.params.max_diag_points
        fg = fr.fg_points
        gi = self.ground.last_inliers
        ids, pos = self.tracker.confirmed()
        normal = self.ground.normal
        return Diagnostics(
            ground_normal=None if normal is None else normal.copy(),
            ground_d=float(self.ground.d),
            ground_inliers=gi[:: max(1, -(-gi.shape[0] // m))] if m else gi[:0],
            foreground=fg[:: max(1, -(-fg.shape[0] // m))] if m else fg[:0],
            track_ids=ids,
            track_positions=pos,
            trajectories=tuple(trajectories),
            directions=directions,
            events=tuple(events),
            dropped_points=int(fr.dropped),
            n_points=int(fr.n_points),
            n_foreground=int(fg.shape[0]),
            n_clusters=int(fr.n_clusters),
            background_ready=bool(fr.background_ready),
        )


@njit(cache=True, nogil=True)
def _range_sq_kept(points, time, min_r2, max_r2):
    """r2 = |p|² in float32 (the x² + y² + z² order of numpy's einsum), keep = finite point and time within
    [min_r2, max_r2] (float32 bounds, as numpy compares a float32 array with a Python float).
    points (n, 3) float32, time (n,) float32 → (r2 (n,) float32, keep (n,) bool, kept count)."""
    n = points.shape[0]
    r2 = np.empty(n, np.float32)
    keep = np.empty(n, np.bool_)
    kept = 0
    for i in range(n):
        x, y, z = points[i, 0], points[i, 1], points[i, 2]
        v = x * x + y * y + z * z
        r2[i] = v
        k = np.isfinite(v) and np.isfinite(time[i]) and v >= min_r2 and v <= max_r2
        keep[i] = k
        kept += k
    return r2, keep, kept
