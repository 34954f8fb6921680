"""A rotating LiDAR: scan pattern, per-firing timing, vehicle motion per firing, sensor effects → a frame.

Scan pattern (sim/sensor/catalogue.py has the conventions): C columns per revolution, column c fires at
t_c = c / (C · rate_hz) after the frame's stamp with azimuth −2π c / C (the head turns clockwise seen from
above) plus each beam's azimuth offset; beam b has the table's elevation. Rays are ordered column by
column, ring (beam sorted by elevation, 0 = lowest) within a column; points keep that firing order.

Truth: the sensor's axes in the world are R_world_sensor = R_world_road @ R_road_sensor; a point in the
sensor frame is range × beam direction (sensor frame); with noise off it is exact.

Per frame (the fast path, DESIGN.md):
1. static background: cast once per sensor pose and cached (recast when R_road_sensor changes), with
   what a frame without vehicles returns (valid rays, labels, intensity);
2. vehicles: poses at each time slice of `cfg.motion_slice_s` (0: per column), interpolated between the
   two SUMO snapshots; for each vehicle only the rays inside its bounding sphere's angular footprint that
   meet its box before the background are moved into its template frame and cast with tfar = the
   background hit; the nearest hit wins;
3. sensor effects from the one generator: range limits, Gaussian range noise, beam angle jitter, dropout,
   intensity, rain (sim/sensor/weather.py).
The per-ray passes of 2 and 3 are fused numba kernels (sim/sensor/kernels.py); with threads > 1 (frames of
≥ PARALLEL_FRAME_MIN_RAYS rays) the range noise is drawn on a pool thread while the vehicles are cast. Frames are bit-identical for any thread count.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import trimesh

from sim.config import SensorConfig
from sim.frames import R_world_vehicle, forward_world
from sim.sensor import kernels
from sim.sensor.catalogue import SensorSpec, check_sensor_config
from sim.sensor.raycast import Hits, ParallelCaster, SceneCaster, VehicleCaster
from sim.sensor.weather import rain
from sim.world.types import (
    LABEL_CLUTTER,
    LABEL_NONE,
    LABEL_ROAD,
    LABEL_TERRAIN,
    LABEL_VEHICLE,
    StaticScene,
    VehicleStates,
)
from sim.world.vehicles import template_keys

# Diffuse reflectivity per class label (index = label): asphalt ~0.1, grass/soil ~0.3, painted poles and
# signs ~0.5, car paint ~0.6. Intensity = reflectivity × |cos incidence| × (R_REF / max(r, R_REF))², in [0, 1].
REFLECTIVITY = np.zeros(8, dtype=np.float32)
REFLECTIVITY[[LABEL_NONE, LABEL_ROAD, LABEL_TERRAIN, LABEL_CLUTTER, LABEL_VEHICLE]] = [0.0, 0.12, 0.3, 0.5, 0.6]
INTENSITY_REF_RANGE_M = 10.0
# frames of fewer rays are cast on one thread, whatever sensor.threads says: a second made an OS1-64 1024×10
# frame no faster alone (1.3 against 1.2 ms) nor in the loop, where the calibrator's thread wants that core
PARALLEL_FRAME_MIN_RAYS = 1 << 17


@dataclass(frozen=True, eq=False)
class LidarFrame:
    """One revolution, in firing order.

    stamp_s       : float, simulation time of the frame's first firing, s
    points_sensor : (n, 3) float32, sensor frame, metres
    time_s        : (n,) float32, firing time since the frame's first firing, s
    ring          : (n,) int16, beam index in elevation order (0 = lowest)
    intensity     : (n,) float32, in [0, 1]
    label         : (n,) uint8, LABEL_ROAD / TERRAIN / CLUTTER / VEHICLE
    instance      : (n,) int32, index into `vehicle_ids`, −1 for static surfaces
    vehicle_ids   : (V,) str, SUMO ids: the rows of states_t0, then those only in states_t1
    vehicles_mid  : VehicleStates of those V vehicles at mid-revolution (truth, for drawing boxes against
                    the motion-smeared scan), or None
    """

    stamp_s: float
    points_sensor: np.ndarray
    time_s: np.ndarray
    ring: np.ndarray
    intensity: np.ndarray
    label: np.ndarray
    instance: np.ndarray
    vehicle_ids: np.ndarray
    vehicles_mid: VehicleStates | None = None

    def __len__(self) -> int:
        return len(self.points_sensor)


# ---- vehicle motion between two snapshots -----------------------------------------------------------

@dataclass(frozen=True, eq=False)
class VehicleTrack:
    """The vehicles of two SUMO snapshots, matched by id, as functions of time.

    ids, vtype, vclass : (V,) the union: rows of states_t0 first, then ids only in states_t1
    dims_m             : (V, 3) float64 length, width, height
    Poses between the snapshots are linear in time (heading on the circle); a vehicle in only one
    snapshot moves from it with its speed along its heading (and slope).
    """

    ids: np.ndarray
    vtype: np.ndarray
    vclass: np.ndarray
    dims_m: np.ndarray
    _c0: np.ndarray
    _c1: np.ndarray
    _h0: np.ndarray
    _dh: np.ndarray
    _s0: np.ndarray
    _ds: np.ndarray
    _r0: np.ndarray  # (V,) roll at the first pose and its change to the second, rad
    _dr: np.ndarray
    _t0: np.ndarray  # (V,) time of the first pose, s
    _rate: np.ndarray  # (V,) 1/(t1 − t0) for interpolated vehicles, 0 for extrapolated ones
    _v: np.ndarray  # (V, 3) velocity for extrapolated vehicles (0 for interpolated), m/s

    @staticmethod
    def between(a: VehicleStates, b: VehicleStates) -> VehicleTrack:
        index_b = {vid: j for j, vid in enumerate(np.asarray(b.ids).tolist())}
        ids_a = np.asarray(a.ids).tolist()
        in_a = set(ids_a)
        only_b = [j for j, vid in enumerate(np.asarray(b.ids).tolist()) if vid not in in_a]
        ja = np.array([index_b.get(vid, -1) for vid in ids_a], dtype=np.int64)  # row in b of each row of a
        both = ja >= 0
        nb = np.array(only_b, dtype=np.int64)

        def cat(field: str, dtype=np.float64) -> np.ndarray:
            va, vb = np.asarray(getattr(a, field)), np.asarray(getattr(b, field))
            return np.concatenate([va.astype(dtype), vb[nb].astype(dtype)])

        c_a = np.asarray(a.centre_world, dtype=np.float64).reshape(-1, 3)
        c_b = np.asarray(b.centre_world, dtype=np.float64).reshape(-1, 3)
        h, s, v, r = cat("heading_rad"), cat("slope_rad"), cat("speed_mps"), cat("roll_rad")
        c0 = np.concatenate([c_a, c_b[nb]])
        c1, h1, s1, r1 = c0.copy(), h.copy(), s.copy(), r.copy()
        n_a = len(ids_a)
        c1[:n_a][both] = c_b[ja[both]]
        h1[:n_a][both] = np.asarray(b.heading_rad, dtype=np.float64)[ja[both]]
        s1[:n_a][both] = np.asarray(b.slope_rad, dtype=np.float64)[ja[both]]
        r1[:n_a][both] = np.asarray(b.roll_rad, dtype=np.float64)[ja[both]]
        dt = float(b.time_s) - float(a.time_s)
        interp = np.zeros(len(c0), dtype=bool)
        interp[:n_a] = both & (dt > 0)
        t0 = np.concatenate([np.full(n_a, float(a.time_s)), np.full(len(nb), float(b.time_s))])
        vel = np.where(interp[:, None], 0.0, v[:, None] * forward_world(h, s).reshape(-1, 3))
        dh = np.where(interp, (h1 - h + np.pi) % (2 * np.pi) - np.pi, 0.0)
        return VehicleTrack(
            ids=cat("ids", object), vtype=cat("vtype", object), vclass=cat("vclass", object),
            dims_m=np.stack([cat("length_m"), cat("width_m"), cat("height_m")], axis=1),
            _c0=c0, _c1=np.where(interp[:, None], c1, c0), _h0=h, _dh=dh, _s0=s,
            _ds=np.where(interp, s1 - s, 0.0), _r0=r, _dr=np.where(interp, r1 - r, 0.0), _t0=t0, _rate=np.where(interp, 1.0 / dt if dt > 0 else 0.0, 0.0),
            _v=vel)

    def __len__(self) -> int:
        return len(self.ids)

    def poses(self, times_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Poses at T times: centre_world (T, V, 3), heading_rad (T, V), slope_rad (T, V), float64."""
        T, V = len(times_s), len(self)
        c, h, s = self.poses_of(np.repeat(np.asarray(times_s, dtype=np.float64), V), np.tile(np.arange(V), T))
        return c.reshape(T, V, 3), h.reshape(T, V), s.reshape(T, V)

    def poses_of(self, times_s: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Poses of vehicles v (P,) at times_s (P,): centre_world (P, 3), heading_rad (P,), slope_rad (P,)."""
        dt = np.asarray(times_s, dtype=np.float64) - self._t0[v]
        alpha = dt * self._rate[v]
        centre = self._c0[v] + alpha[:, None] * (self._c1[v] - self._c0[v]) + dt[:, None] * self._v[v]
        return centre, self._h0[v] + alpha * self._dh[v], self._s0[v] + alpha * self._ds[v]

    def roll_of(self, times_s: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Roll (P,) float64, rad, of vehicles v (P,) at times_s (P,) (linear between the snapshots)."""
        alpha = (np.asarray(times_s, dtype=np.float64) - self._t0[v]) * self._rate[v]
        return self._r0[v] + alpha * self._dr[v]

    def max_travel_m(self, duration_s: float) -> np.ndarray:
        """(V,) float64, how far each vehicle's centre moves in duration_s, metres."""
        return (np.linalg.norm((self._c1 - self._c0) * self._rate[:, None] + self._v, axis=1) * duration_s)

    def max_turn_rad(self, duration_s: float) -> np.ndarray:
        """(V,) float64, how far heading, slope and roll turn together in duration_s, radians."""
        return (np.abs(self._dh) + np.abs(self._ds) + np.abs(self._dr)) * self._rate * duration_s

    def states_at(self, t_s: float) -> VehicleStates:
        """The vehicles at one instant, as VehicleStates (truth boxes at a firing time)."""
        c, h, s = self.poses(np.array([t_s]))
        speed = np.linalg.norm((self._c1 - self._c0) * self._rate[:, None] + self._v, axis=1)
        V = len(self)
        return VehicleStates(time_s=float(t_s), ids=self.ids, vtype=self.vtype, vclass=self.vclass,
                             centre_world=c[0], heading_rad=h[0], slope_rad=s[0], speed_mps=speed,
                             length_m=self.dims_m[:, 0], width_m=self.dims_m[:, 1], height_m=self.dims_m[:, 2],
                             roll_rad=self.roll_of(np.full(V, float(t_s)), np.arange(V)))


# ---- the sensor -------------------------------------------------------------------------------------

def beam_directions(spec: SensorSpec, columns: int) -> tuple[np.ndarray, np.ndarray]:
    """Nominal ray azimuth and elevation of every (column, ring), sensor frame, radians.

    Returns az_rad, el_rad : (columns · B,) float64, column-major (ray k = column · B + ring).
    """
    col_az = -2.0 * np.pi * np.arange(columns) / columns  # clockwise rotation seen from above
    az = col_az[:, None] + np.radians(spec.azimuth_offset_deg)[None, :]
    el = np.broadcast_to(np.radians(spec.elevation_deg)[None, :], az.shape)
    return az.ravel(), np.ascontiguousarray(el).ravel()


def _unit(az: np.ndarray, el: np.ndarray) -> np.ndarray:
    ce = np.cos(el)
    return np.stack([ce * np.cos(az), ce * np.sin(az), np.sin(el)], axis=-1)


@dataclass(frozen=True, eq=False)
class _Background:
    """The static background cast for one sensor pose (all arrays per ray, length N): what a frame without
    vehicles returns, before noise."""

    key: bytes
    t_m: np.ndarray  # (N,) float32, nearest static hit (inf: none within max range)
    label: np.ndarray  # (N,) uint8
    intensity: np.ndarray  # (N,) float32, in [0, 1]
    valid: np.ndarray  # (N,) bool, t_m within [min_range_m, max_range_m]: a return
    n_valid: int
    chunk_valid: np.ndarray  # (T,) int64, returns among the rays of each chunk (Lidar.chunk_bounds)


@dataclass(frozen=True, eq=False)
class _Pairs:
    """A frame's (slice, vehicle) pairs that may matter (P of them), ordered by template, each with the
    vehicle's pose at its slice's time.

    slice, vehicle : (P,) int64; sphere_s : (P, 3) float64, bounding-sphere centre, sensor frame, metres;
    radius_m : (P,) float64; M_tpl_sensor : (P, 9) float32, row-major sensor → template-frame matrix
    (S⁻¹Rᵀ R_local_sensor); origin_tpl : (P, 3) float32, the sensor in the template frame; box_lo, box_hi :
    (P, 3) float64, the template's bounding box (template frame) grown over rounding; inv_scale : (P, 3)
    float64, vehicle → template scale; keys : the template names; bounds : (K + 1,) int64, pairs
    bounds[i]:bounds[i + 1] use template keys[i].
    """

    slice: np.ndarray
    vehicle: np.ndarray
    sphere_s: np.ndarray
    radius_m: np.ndarray
    M_tpl_sensor: np.ndarray
    origin_tpl: np.ndarray
    box_lo: np.ndarray
    box_hi: np.ndarray
    inv_scale: np.ndarray
    keys: list[str]
    bounds: np.ndarray

    def beyond_m(self, range_m: float) -> bool:
        """Whether every pair's bounding sphere lies farther than range_m from the sensor."""
        return bool(np.all(np.linalg.norm(self.sphere_s, axis=1) - self.radius_m * (1.0 + 1e-6) - 1e-4 > range_m))


@dataclass(frozen=True, eq=False)
class _VehicleRays:
    """A frame's vehicle candidate rays in their templates' frames (sim/sensor/kernels.template_rays), in
    pair order: ray (m,) int64, pair (m,) int64, o_tpl, d_tpl (m, 3) float32, tfar_m (m,) float32;
    rays bounds[i]:bounds[i + 1] go to template keys[i]."""

    ray: np.ndarray
    pair: np.ndarray
    o_tpl: np.ndarray
    d_tpl: np.ndarray
    tfar_m: np.ndarray
    bounds: np.ndarray


class Lidar:
    """A spinning LiDAR at a fixed place: `scan()` gives one revolution.

    spec                : SensorSpec (beam table, ranges)
    cfg                 : SensorConfig (columns, rate, noise, motion slice, threads); checked against spec,
                          unset columns/rate_hz filled from its native mode (self.cfg is the filled one)
    scene               : StaticScene, world frame
    templates           : {template key → trimesh in the vehicle frame} (sim.world.vehicles.vehicle_templates())
    sensor_origin_world : (3,) float64, metres
    R_world_road        : (3, 3) float64, the road frame's axes at the site, world frame
    rng                 : the generator every noise draw comes from
    """

    def __init__(self, spec: SensorSpec, cfg: SensorConfig, scene: StaticScene,
                 templates: dict[str, trimesh.Trimesh], sensor_origin_world: np.ndarray,
                 R_world_road: np.ndarray, rng: np.random.Generator):
        cfg = check_sensor_config(spec, cfg)  # unset rate and columns: the model's native mode
        self.spec, self.cfg, self.rng = spec, cfg, rng
        self.origin_world = np.asarray(sensor_origin_world, dtype=np.float64).reshape(3)
        self.R_world_road = np.asarray(R_world_road, dtype=np.float64)
        self.templates = templates
        C, B = cfg.columns, spec.beams
        self.columns, self.beams = C, B
        # scan pattern: per-ray nominal direction (sensor frame), per-column firing time
        self.az_rad, self.el_rad = beam_directions(spec, C)
        self.dirs_sensor = _unit(self.az_rad, self.el_rad)  # (N, 3) float64
        self.dirs_sensor32 = self.dirs_sensor.astype(np.float32)
        self.col_time_s = np.arange(C) / (C * cfg.rate_hz)  # (C,) float64
        self.col_time_s32 = self.col_time_s.astype(np.float32)  # a return's time_s: its column's
        # motion slices: runs of columns that share one vehicle pose (at the slice's mean firing time)
        if cfg.motion_slice_s > 0:
            slice_of_col = np.floor(self.col_time_s / cfg.motion_slice_s + 1e-9).astype(np.int64)
            _, self.slice_of_col = np.unique(slice_of_col, return_inverse=True)
        else:
            self.slice_of_col = np.arange(C)
        n_slices = int(self.slice_of_col.max()) + 1
        self.slice_time_s = (np.bincount(self.slice_of_col, self.col_time_s, n_slices)
                             / np.bincount(self.slice_of_col, minlength=n_slices))
        cols = np.arange(C)
        self.slice_col_lo = np.full(n_slices, C, np.int64)
        np.minimum.at(self.slice_col_lo, self.slice_of_col, cols)
        self.slice_col_hi = np.zeros(n_slices, np.int64)
        np.maximum.at(self.slice_col_hi, self.slice_of_col, cols)
        self._el_sorted = np.radians(spec.elevation_deg)
        self._off = np.radians(spec.azimuth_offset_deg)
        self._off_mid = (self._off.max() + self._off.min()) / 2
        self._off_half = (self._off.max() - self._off.min()) / 2
        # engines, built once
        self.caster = ParallelCaster(cfg.threads if C * B >= PARALLEL_FRAME_MIN_RAYS else 1)
        self.static = SceneCaster(scene, self.origin_world)
        self.vehicles = VehicleCaster(templates)
        self._background: _Background | None = None
        self._slot_of_ray = np.full(C * B, -1, np.int32)  # scratch of kernels.nearest_hits, −1 between frames
        # the frame's rays in one chunk of whole columns per thread (kernels.frame_returns)
        self.parallel_frame = self.caster.threads > 1
        n_chunks = self.caster.threads if self.parallel_frame else 1
        self.chunk_cols = np.arange(n_chunks + 1) * C // n_chunks
        self.chunk_bounds = self.chunk_cols * B

    # -- 1. background --------------------------------------------------------------------------------
    def ray_directions_local(self, R_road_sensor: np.ndarray) -> np.ndarray:
        """(columns · B, 3) float32 unit directions of every ray in the sensor-local frame (world axes), in
        firing order: the rays a frame casts (benchmarks cast the same rays through raw Embree)."""
        return (self.dirs_sensor @ (self.R_world_road @ np.asarray(R_road_sensor, np.float64)).T).astype(np.float32)

    def _static_background(self, R_local_sensor: np.ndarray) -> _Background:
        key = R_local_sensor.tobytes()
        if self._background is not None and self._background.key == key:
            return self._background
        spec = self.spec
        dirs_local = (self.dirs_sensor @ R_local_sensor.T).astype(np.float32)
        origins = np.zeros_like(dirs_local)
        hits = self.static.cast(self.caster, origins, dirs_local, spec.max_range_m)
        hit = hits.prim >= 0
        label = np.zeros(len(hits.prim), np.uint8)
        label[hit] = self.static.face_label[hits.prim[hit]]
        valid = (hits.t_m >= spec.min_range_m) & (hits.t_m <= spec.max_range_m)
        chunk_valid = np.add.reduceat(valid.astype(np.int64), self.chunk_bounds[:-1])
        self._background = _Background(key, hits.t_m, label,
                                       _intensity(label, _cos_incidence(hits.normal, dirs_local), hits.t_m),
                                       valid, int(chunk_valid.sum()), chunk_valid)
        return self._background

    # -- 2. vehicles ----------------------------------------------------------------------------------
    def _active_pairs(self, track: VehicleTrack, stamp_s: float, box_centre_v: np.ndarray, radius_m: np.ndarray,
                      R_local_sensor: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The (slice, vehicle) pairs worth a closer look: slices whose columns may see the sphere that
        bounds the vehicle over the whole revolution (its bounding sphere at mid-frame, grown by how far
        it moves and turns). Returns s_idx, v_idx (P,) int64."""
        C, V = self.columns, len(track)
        period_s = 1.0 / self.cfg.rate_hz
        t_mid = np.full(V, stamp_s + period_s / 2)
        centre_w, heading, slope = track.poses_of(t_mid, np.arange(V))
        roll = track.roll_of(t_mid, np.arange(V))
        sphere = centre_w - self.origin_world + _rotate(heading, slope, box_centre_v, roll)
        grow = track.max_travel_m(period_s / 2) + np.linalg.norm(box_centre_v, axis=1) * track.max_turn_rad(period_s / 2)
        q = sphere @ R_local_sensor  # sensor frame (row form of R_local_sensorᵀ p)
        centre_col, half_col = self._column_window(q, radius_m + grow)
        # columns [centre − half, centre + half] (wrapped) → the slices that hold them
        lo = np.floor(centre_col - half_col).astype(np.int64)
        n_cols = np.minimum(np.floor(centre_col + half_col).astype(np.int64) - lo + 1, C)
        first_slice = self.slice_of_col[lo % C]
        last_slice = self.slice_of_col[(lo + n_cols - 1) % C]
        n_slices = len(self.slice_time_s)
        count = (last_slice - first_slice) % n_slices + 1
        count = np.where(n_cols >= C, n_slices, count)
        first_slice = np.where(n_cols >= C, 0, first_slice)
        v_idx = np.repeat(np.arange(V), count)
        s_idx = (np.arange(len(v_idx)) - np.repeat(np.cumsum(count) - count, count) + first_slice[v_idx]) % n_slices
        return s_idx, v_idx

    def _column_window(self, q: np.ndarray, radius_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Fractional column of the axis of the cone a sphere (centre q (P, 3), sensor frame) subtends, and a
        conservative half-width in columns (the cone's azimuth extent asin(sin α / cos el), widened by the
        beams' azimuth-offset spread); half-width C where the cone holds the spin axis."""
        C = self.columns
        dist = np.linalg.norm(q, axis=1)
        sin_a = np.clip(radius_m / np.maximum(dist, 1e-12), 0.0, 1.0)
        el_q = np.arcsin(np.clip(q[:, 2] / np.maximum(dist, 1e-12), -1.0, 1.0))
        full = (sin_a >= 1.0) | (np.abs(el_q) + np.arcsin(sin_a) >= np.pi / 2 - 1e-9)
        half_w = np.arcsin(np.clip(sin_a / np.maximum(np.cos(el_q), 1e-12), 0.0, 1.0))
        per_rad = C / (2.0 * np.pi)
        centre_col = (-np.arctan2(q[:, 1], q[:, 0]) + self._off_mid) * per_rad
        return centre_col, np.where(full, float(C), (half_w + self._off_half) * per_rad + 1.0)

    def _vehicle_pairs(self, track: VehicleTrack, stamp_s: float, R_local_sensor: np.ndarray) -> _Pairs:
        """The (slice, vehicle) pairs that may matter, ordered by template so that each template's rays are
        one contiguous run, and each pair's pose at its slice's time (local frame, float64 first)."""
        V = len(track)
        states_like = VehicleStates(0.0, track.ids, track.vtype, track.vclass, np.zeros((V, 3)), np.zeros(V),
                                    np.zeros(V), np.zeros(V), track.dims_m[:, 0], track.dims_m[:, 1],
                                    track.dims_m[:, 2])
        keys = template_keys(self.templates, states_like) if V else np.zeros(0, str)
        key_names, key_of_v = np.unique(keys.astype(str), return_inverse=True)
        # per-axis scale template → vehicle dimensions (as sim.world.vehicles.vehicle_scales, from cached bounds)
        lo_t = np.array([self.vehicles.box_lo[k] for k in key_names]).reshape(-1, 3)[key_of_v]
        hi_t = np.array([self.vehicles.box_hi[k] for k in key_names]).reshape(-1, 3)[key_of_v]
        scale = track.dims_m / (hi_t - lo_t)
        lo, hi = lo_t * scale, hi_t * scale
        box_centre_v, radius = (lo + hi) / 2.0, np.linalg.norm(hi - lo, axis=1) / 2.0
        s_idx, v_idx = self._active_pairs(track, stamp_s, box_centre_v, radius, R_local_sensor)
        order = np.argsort(key_of_v[v_idx], kind="stable")
        s_idx, v_idx = s_idx[order], v_idx[order]
        centre_w, heading, slope = track.poses_of(stamp_s + self.slice_time_s[s_idx], v_idx)
        roll = track.roll_of(stamp_s + self.slice_time_s[s_idx], v_idx)
        centre_l = centre_w - self.origin_world
        sphere_s = (centre_l + _rotate(heading, slope, box_centre_v[v_idx], roll)) @ R_local_sensor
        # rays into template frames, per pair: o' = S⁻¹Rᵀ(0 − c), d' = S⁻¹Rᵀ R_local_sensor d_sensor
        inv_s = 1.0 / scale[v_idx]  # (P, 3)
        R_vw = np.swapaxes(R_world_vehicle(heading, slope, roll), 1, 2)  # (P, 3, 3) world → vehicle
        M = ((R_vw @ R_local_sensor) * inv_s[:, :, None]).astype(np.float32).reshape(-1, 9)
        o_p = ((R_vw @ -centre_l[:, :, None])[:, :, 0] * inv_s).astype(np.float32).reshape(-1, 3)
        margin = 1e-3 * (hi_t - lo_t)[v_idx] + 1e-4  # the box of the template's vertices, grown over rounding
        bounds = np.searchsorted(key_of_v[v_idx], np.arange(len(key_names) + 1))
        return _Pairs(s_idx, v_idx, sphere_s.reshape(-1, 3), radius[v_idx], M, o_p, lo_t[v_idx] - margin,
                      hi_t[v_idx] + margin, inv_s, list(key_names), bounds)

    def _template_rays(self, pairs: _Pairs, bg: _Background) -> _VehicleRays:
        """The rays inside each pair's cone (kernels.cone_spans) that meet its template's box before the
        background, moved into the template's frame (kernels.template_rays)."""
        spans = kernels.cone_spans(pairs.slice, pairs.sphere_s, pairs.radius_m, self._el_sorted,
                                   np.sin(self._el_sorted), np.cos(self._el_sorted), self._off, self.slice_col_lo,
                                   self.slice_col_hi, self.columns)
        ray, pair, o_tpl, d_tpl, tfar = kernels.template_rays(
            *spans, self.beams, pairs.M_tpl_sensor, pairs.origin_tpl, pairs.box_lo, pairs.box_hi,
            self.dirs_sensor32, bg.t_m, np.float32(self.spec.max_range_m))
        return _VehicleRays(ray, pair, o_tpl, d_tpl, tfar, np.searchsorted(pair, pairs.bounds))

    # -- 3. the frame ---------------------------------------------------------------------------------
    def scan(self, stamp_s: float, R_road_sensor: np.ndarray, states_t0: VehicleStates,
             states_t1: VehicleStates) -> LidarFrame:
        """One revolution from stamp_s lasting 1/rate_hz; vehicles at their poses at each firing time
        (linear between states_t0 and states_t1, matched by id)."""
        cfg, spec, rng = self.cfg, self.spec, self.rng
        R_local_sensor = self.R_world_road @ np.asarray(R_road_sensor, dtype=np.float64)
        bg = self._static_background(R_local_sensor)
        track = VehicleTrack.between(states_t0, states_t1)
        pairs = self._vehicle_pairs(track, stamp_s, R_local_sensor)
        # range noise, one standard normal per return in firing order; where no vehicle comes within the
        # minimum range every static return stays, so the first bg.n_valid draws run on a pool thread while
        # the vehicle rays are made and cast (two fills draw what one fill draws)
        noise = np.empty(len(bg.t_m) if cfg.range_noise_m > 0 else 0, np.float32)  # n ≤ N; pages touched: n
        n_early = bg.n_valid if len(noise) and self.parallel_frame and pairs.beyond_m(spec.min_range_m) else 0
        early = self.caster.share([functools.partial(rng.standard_normal, out=noise[:n_early], dtype=np.float32)]
                                  if n_early else [])
        vr = self._template_rays(pairs, bg)
        hits = self.vehicles.cast_segments(self.caster, pairs.keys, vr.bounds, vr.o_tpl, vr.d_tpl, vr.tfar_m)
        early.finish()
        ray, r, points, time_s, ring, intensity, label, instance = self._returns(bg, pairs, vr, hits, noise, n_early)
        # the other sensor effects, drawn after the range noise in a fixed order from the one generator
        n = len(time_s)
        if cfg.angle_jitter_deg > 0:
            # the reported direction deviates from the true ray (encoder/calibration noise); cast unchanged
            sigma = np.radians(cfg.angle_jitter_deg)
            el = self.el_rad[ray] + sigma * rng.standard_normal(n)
            az = self.az_rad[ray] + sigma * rng.standard_normal(n) / np.cos(self.el_rad[ray])
            points = (r[:, None] * _unit(az, el).astype(np.float32)).astype(np.float32)
        keep = rng.random(n, dtype=np.float32) >= cfg.dropout if cfg.dropout > 0 else None
        if cfg.rain_rate_mm_h > 0:  # sim/sensor/weather.py: returns lost with range, near returns from drops
            wet, near, points = rain(points, cfg.rain_rate_mm_h, spec.max_range_m, rng)
            label = np.where(near, np.uint8(LABEL_NONE), label)
            instance, intensity = np.where(near, -1, instance), np.where(near, np.float32(0), intensity)
            keep = wet if keep is None else keep & wet
        if keep is not None:
            points, time_s, ring, intensity = points[keep], time_s[keep], ring[keep], intensity[keep]
            label, instance = label[keep], instance[keep]
        return LidarFrame(stamp_s=float(stamp_s), points_sensor=points, time_s=time_s, ring=ring,
                          intensity=intensity, label=label, instance=instance,
                          vehicle_ids=np.asarray(track.ids, dtype=str) if len(track) else np.zeros(0, dtype=str),
                          vehicles_mid=track.states_at(stamp_s + 0.5 / cfg.rate_hz))

    def _returns(self, bg: _Background, pairs: _Pairs, vr: _VehicleRays, hits: Hits, noise: np.ndarray,
                 n_drawn: int) -> tuple[np.ndarray, ...]:
        """The frame's returns (kernels.frame_returns' `out`): the nearest surface per ray, the background
        unless a vehicle is nearer, with range noise (noise[:n_drawn] drawn already, the rest drawn here)
        and intensity; one chunk of rays per thread."""
        cfg, spec = self.cfg, self.spec
        min_r, max_r = np.float32(spec.min_range_m), np.float32(spec.max_range_m)
        try:
            kernels.nearest_hits(vr.ray, hits.t_m, self._slot_of_ray)
            counts = kernels.count_returns(vr.ray, hits.t_m, self._slot_of_ray, bg.valid, bg.chunk_valid,
                                           self.chunk_bounds, min_r, max_r)
            starts = np.concatenate([[0], np.cumsum(counts)])
            n = int(starts[-1])
            if len(noise):
                self.rng.standard_normal(out=noise[n_drawn:n], dtype=np.float32)
            out = _frame_arrays(n, with_rays=cfg.angle_jitter_deg > 0)
            background = (bg.t_m, bg.label, bg.intensity)
            vehicles = (self._slot_of_ray, hits.t_m, vr.pair, hits.normal, vr.d_tpl, pairs.vehicle.astype(np.int32),
                        pairs.inv_scale, np.uint8(LABEL_VEHICLE))

            def fill(c: int) -> None:  # returns starts[c]:starts[c + 1], those of the rays of chunk c
                kernels.frame_returns(self.chunk_cols[c], self.chunk_cols[c + 1], starts[c], starts[c + 1], out,
                                      background, vehicles, self.dirs_sensor32, self.col_time_s32, min_r, max_r,
                                      noise[:n], np.float32(cfg.range_noise_m), REFLECTIVITY[LABEL_VEHICLE],
                                      np.float32(INTENSITY_REF_RANGE_M))

            self.caster.share([functools.partial(fill, c) for c in range(len(counts))]).finish()
            return out
        finally:
            kernels.clear_slots(vr.ray, self._slot_of_ray)

    def close(self) -> None:
        self.caster.close()


def _rotate(heading_rad: np.ndarray, slope_rad: np.ndarray, v: np.ndarray, roll_rad: np.ndarray) -> np.ndarray:
    """R_world_vehicle(heading, slope, roll) @ v for (P,) angles and (P, 3) vehicle-frame vectors → (P, 3)."""
    ch, sh, cs, ss = np.cos(heading_rad), np.sin(heading_rad), np.cos(slope_rad), np.sin(slope_rad)
    cr, sr = np.cos(roll_rad), np.sin(roll_rad)
    x, y, z = v[:, 0], cr * v[:, 1] - sr * v[:, 2], sr * v[:, 1] + cr * v[:, 2]  # Rx(roll) first
    # R's columns: forward (ch cs, sh cs, ss), left (−sh, ch, 0), up (−ch ss, −sh ss, cs)
    return np.stack([ch * cs * x - sh * y - ch * ss * z, sh * cs * x + ch * y - sh * ss * z, ss * x + cs * z], axis=1)


def _frame_arrays(n: int, with_rays: bool) -> tuple[np.ndarray, ...]:
    """Empty outputs of kernels.frame_returns for n returns (ray and range_m only if with_rays)."""
    m = n if with_rays else 0
    return (np.empty(m, np.int64), np.empty(m, np.float32), np.empty((n, 3), np.float32), np.empty(n, np.float32),
            np.empty(n, np.int16), np.empty(n, np.float32), np.empty(n, np.uint8), np.empty(n, np.int32))


def _intensity(label: np.ndarray, cos_inc: np.ndarray, r_true_m: np.ndarray) -> np.ndarray:
    """(n,) float32 in [0, 1]: reflectivity × |cos incidence| × (R_REF / max(r, R_REF))², all float32
    (sim/sensor/kernels.py repeats it for vehicle returns)."""
    fall = (INTENSITY_REF_RANGE_M / np.maximum(r_true_m, INTENSITY_REF_RANGE_M)) ** 2
    return np.clip(REFLECTIVITY[label] * cos_inc * fall, 0.0, 1.0).astype(np.float32)


def _cos_incidence(normal: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """|cos| of the angle between (unnormalised) normals and unit directions; 0 where the normal is 0."""
    num = np.abs(np.einsum("ij,ij->i", normal, dirs))
    den = np.linalg.norm(normal, axis=1)
    return np.where(den > 0, num / np.maximum(den, 1e-30), 0.0).astype(np.float32)
