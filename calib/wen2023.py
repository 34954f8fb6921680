"""The online calibrator of Wen et al. 2023 (Sensors 23(17) 7542), from raw scans to Euler angles.

Per frame: clean → range image → background/foreground → road plane (every few frames) → clusters →
tracked points → tracks; per finished vehicle: smoothed trajectory → direction → statistics → X;
then the ideal frame (X, road plane) → R and Euler angles. Adaptive: a ground-normal jump, a moved
static scene, or a run of direction residuals of one sign is a mount change; the state restarts from
the new evidence without a manual reset.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any

import numpy as np

from calib.api import Diagnostics, Estimate, Scan
from calib.background import RangeBackground
from calib.detection import Detections, cluster_points, describe_clusters
from calib.directions import DirectionStats, track_direction
from calib.frame import euler_rpy_deg, road_frame
from calib.ground import GroundModel
from calib.params import Wen2023Params
from calib.rangeimage import BeamTable, ColumnModel, azimuth_rad, column_spacing_rad
from calib.tracking import Tracker

_MIN_VEHICLE_HEIGHT_M = 0.4  # a cluster whose top is lower is road-surface noise, not a vehicle
MOUNT_CHANGE = "mount change detected"


class Wen2023:
    """`make_calibrator("wen2023", **params)`; see `Wen2023Params` for the keys."""

    def __init__(self, **params: Any) -> None:
        self.params = Wen2023Params.from_overrides(**params)
        self.name = "wen2023-oracle" if self.params.oracle else "wen2023"
        self.oracle = self.params.oracle  # the loop hands Scan.instance to oracle calibrators only
        self.reset()

    def reset(self) -> None:
        p = self.params
        self._rng = np.random.default_rng(p.seed)
        self._ground = GroundModel(p.ransac_iterations, p.ransac_threshold_m, p.max_tilt_deg,
                                   p.ground_jump_deg, self._rng)
        self._dirs = DirectionStats(p.min_vehicles, p.dir_gate_deg)
        self._tracker = Tracker(p)
        self._beams: BeamTable | None = None
        self._columns: ColumnModel | None = None
        self._background: RangeBackground | None = None
        self._n_rings = 0
        self._last_stamp: float | None = None
        self._frame = 0
        self._trajectories: deque = deque(maxlen=5)
        self._bends: deque = deque(maxlen=15)  # curvature sign of recent tracks (0 = straight)
        self._R = np.eye(3)
        self._has_estimate = False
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
        pts = pts.astype(np.float32, copy=False)
        t = t.astype(np.float32, copy=False)
        r2 = np.einsum("ij,ij->i", pts, pts)
        p = self.params
        keep = np.isfinite(r2) & np.isfinite(t) & (r2 >= p.min_range_m**2) & (r2 <= p.max_range_m**2)
        ring = None if scan.ring is None else np.asarray(scan.ring)
        inst = None if scan.instance is None else np.asarray(scan.instance)
        if not keep.all():
            pts, t, r2 = pts[keep], t[keep], r2[keep]
            ring = None if ring is None else ring[keep]
            inst = None if inst is None else inst[keep]
        return pts, t, stamp, ring, inst, np.sqrt(r2), n - pts.shape[0]

    # -- background -------------------------------------------------------------------------------------
    def _pixels(self, pts: np.ndarray, rng_m: np.ndarray, ring: np.ndarray | None):
        """(flat pixel index (n,) int64, valid (n,) bool, ring (n,) int64) of each point in the range image."""
        sin_el = pts[:, 2] / rng_m
        az = azimuth_rad(pts[:, 0], pts[:, 1])
        if self._columns is None:  # first frame: learn the image geometry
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
        rr = self._beams.ring(sin_el) if ring is None else ring.astype(np.int64)
        valid = (rr >= 0) & (rr < self._n_rings)
        if not valid.all():
            rr = np.where(valid, rr, 0)
        col = self._columns.column(az, rr)
        return rr * self._columns.columns + col, valid, rr

    # -- mount changes -----------------------------------------------------------------------------------
    def _mount_changed(self, ground_too: bool) -> None:
        self._tracker.clear()
        self._dirs.reset()
        self._bends.clear()
        if ground_too:
            self._ground.reset()
        if self._background is not None:
            self._background.relearn()

    # -- the step ---------------------------------------------------------------------------------------
    def update(self, scan: Scan) -> Estimate:
        """One frame in, the current estimate out (see the module docstring for the stages)."""
        p = self.params
        pts, t_rel, stamp, ring, inst, rng_m, dropped = self._clean(scan)
        self._last_stamp = stamp
        self.dropped_total += dropped
        events: list[str] = []
        fg = labels = rings = None
        bg_ready = False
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
            pixel, valid, rings = self._pixels(pts, rng_m, ring)
            fg, scene_moved = self._background.classify(pixel[valid], rng_m[valid])
            if fg is not None and not valid.all():
                full = np.zeros(n, bool)
                full[valid] = fg
                fg = full
            if scene_moved:
                events.append("background relearn")
                self._background.relearn()
                self._tracker.clear()
                fg = None
            bg_ready = self._background.ready
        # 2. road plane, every few frames, on background points
        if n and (self._ground.normal is None or self._frame % p.ground_every_n_frames == 0
                  or "background relearn" in events):
            cand = pts if fg is None else pts[~fg]
            near = np.einsum("ij,ij->i", cand, cand) <= p.ground_max_range_m**2
            cand = cand[near]
            if cand.shape[0] > p.ransac_points:
                cand = cand[self._rng.choice(cand.shape[0], p.ransac_points, replace=False)]
            if self._ground.fit(cand.astype(np.float64)):
                events.append(MOUNT_CHANGE)
                self._mount_changed(ground_too=False)
                fg = None
        # 3. detection: clusters → one tracked point each
        dets = Detections.empty()
        x_now = self._dirs.mean()
        u = None
        if x_now is not None and self._ground.normal is not None:
            u = x_now - (x_now @ self._ground.normal) * self._ground.normal
            u /= np.linalg.norm(u)
        fg_pts = np.zeros((0, 3), np.float32)
        if fg is not None and self._ground.normal is not None:
            fg_pts = pts[fg]
            if labels is None:
                axes = None if u is None else np.vstack([u, np.cross(self._ground.normal, u),
                                                         self._ground.normal])
                labels = cluster_points(fg_pts, p.cluster_voxel_m, axes, p.cluster_along_voxel_m)
            dets = describe_clusters(fg_pts, t_rel[fg], labels, self._ground.normal, self._ground.d, u,
                                     p.cluster_min_points, p.cluster_max_extent_m, _MIN_VEHICLE_HEIGHT_M,
                                     None if rings is None else rings[fg], self._n_rings)
        # 4. tracking; 5. per finished vehicle: direction → statistics (→ mount change?)
        if fg is not None:
            for trk in self._tracker.step(dets, stamp, u, self._dirs.next_generation()):
                self._finish_vehicle(trk, events)
        self._frame += 1
        return self._estimate(stamp, events, dropped, n, fg_pts, dets.count, bg_ready)

    def _finish_vehicle(self, trk, events: list[str]) -> None:
        p = self.params
        vd = track_direction(trk.positions, trk.times, self._ground.normal)
        if (vd is None or trk.positions.shape[0] < p.min_track_detections or vd.span_m < p.min_track_span_m
                or vd.speed_mps < p.min_speed_mps):
            return  # too short or stationary
        self._trajectories.append(trk.positions)
        # the road bends when most recent vehicles drive curved paths (an S-bend gives both signs); a
        # curved track among straight ones is a lane change, not a bend
        bend = int(np.sign(vd.bend_sign)) if vd.curved else 0
        self._bends.append(bend)
        votes = np.array(self._bends)
        road_bends = bend != 0 and np.count_nonzero(votes) >= max(3, 0.6 * votes.size)
        if road_bends and vd.curve_rms_m <= p.straightness_max_m:
            direction = vd.tangent  # a smooth bend: its tangent at the sensor's station
        elif vd.rms_m <= p.straightness_max_m:
            direction = vd.direction  # a straight drive: the paper's direction vector
        else:
            return  # neither (a lane change): its direction is not the road's
        self._dirs.add(vd, trk.gen, self._ground.normal, direction)
        # a run of same-sign residuals beyond bump_dir_deg: the sensor turned about the road normal
        if self._dirs.count >= p.min_vehicles:
            last = list(self._dirs.recent)[-p.bump_window:]
            res = np.array([e[2] if e[2] is not None else 0.0 for e in last])
            for sign in (1.0, -1.0):
                votes = [e for e, r in zip(last, res) if sign * r > p.bump_dir_deg]
                vote_res = np.array([e[2] for e in votes])
                # a turned sensor shifts every vehicle alike; scattered residuals are the road's doing
                agree = vote_res.size and np.std(vote_res) <= 0.3 * abs(np.mean(vote_res))
                if len(votes) >= p.bump_votes and agree:
                    events.append(MOUNT_CHANGE)
                    self._mount_changed(ground_too=False)
                    self._dirs.reseed(votes)
                    return

    # -- output -----------------------------------------------------------------------------------------
    def _estimate(self, stamp, events, dropped, n, fg_pts, n_clusters, bg_ready) -> Estimate:
        p = self.params
        x = self._dirs.mean()
        normal = self._ground.normal
        fitted = self._dirs.fitted
        if x is not None and normal is not None:
            self._R = road_frame(x, normal, p.x_in_plane)
            self._has_estimate = True
        ready = self._has_estimate and normal is not None and self._dirs.count >= p.min_vehicles
        if self._has_estimate:
            roll, pitch, yaw = euler_rpy_deg(self._R)
            unc = float(np.hypot(self._dirs.spread_deg(), self._ground.sigma_deg())) if ready else 180.0
        else:
            roll = pitch = yaw = 0.0
            unc = 180.0
        ids, pos = self._tracker.confirmed()
        m = p.max_diag_points
        fg_diag = fg_pts[:: max(1, -(-fg_pts.shape[0] // m))] if m else fg_pts[:0]
        gi = self._ground.last_inliers
        diag = Diagnostics(
            ground_normal=None if normal is None else normal.copy(),
            ground_d=float(self._ground.d),
            ground_inliers=gi[:: max(1, -(-gi.shape[0] // m))] if m else gi[:0],
            foreground=fg_diag,
            track_ids=ids,
            track_positions=pos,
            trajectories=tuple(self._trajectories),
            directions=self._dirs.recent_directions(),
            events=tuple(events),
            dropped_points=int(dropped),
            n_points=int(n),
            n_foreground=int(fg_pts.shape[0]),
            n_clusters=int(n_clusters),
            background_ready=bool(bg_ready),
        )
        return Estimate(
            ready=bool(ready), R=self._R.copy(), roll_deg=roll, pitch_deg=pitch, yaw_deg=yaw,
            vehicles_fitted=int(fitted), uncertainty_deg=unc, diagnostics=diag, name=self.name,
            oracle=p.oracle, stamp=stamp,
        )


def make_oracle(**params: Any) -> Wen2023:
    """The ORACLE variant (ablation only): detections from Scan.instance, everything after unchanged."""
    return Wen2023(**{**params, "oracle": True})
