"""Fused per-ray passes of a LiDAR frame (numba): one loop each where numpy made several passes.

The kernels that compute a frame's values repeat numpy's float operations in numpy's order and precision
(float32 where the numpy code was float32, products and sums left to right), so a frame is bit-identical to
the numpy formulation they replaced; cone_spans and the box test of template_rays only choose which rays are
cast, with margins (a ray they drop cannot hit the vehicle), so their rounding does not reach the frame.
`cache=True`: compiled once per checkout into __pycache__ (a cold process compiles them in ~3 s).

Ray index k = column · beams + ring (sim/sensor/lidar.py). Vehicle candidates: a ray k of a (slice,
vehicle) pair p, moved into the pair's template frame; a pair's rays are runs of columns per ring ("spans").
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def _meets_box(o: np.ndarray, d: np.ndarray, lo: np.ndarray, hi: np.ndarray, tfar: float) -> bool:
    """Whether the segment o + t·d, t in [0, tfar], meets the box [lo, hi] (slab test, float64)."""
    t_in, t_out = 0.0, tfar
    for a in range(3):
        oa, da = np.float64(o[a]), np.float64(d[a])
        if da == 0.0:
            if oa < lo[a] or oa > hi[a]:
                return False
            continue
        t1, t2 = (lo[a] - oa) / da, (hi[a] - oa) / da
        t_in, t_out = max(t_in, min(t1, t2)), min(t_out, max(t1, t2))
        if t_in > t_out:
            return False
    return True


@njit(cache=True, nogil=True)
def cone_spans(pair_slice, centre_s, radius_m, el_ring, sin_el_ring, cos_el_ring, off_ring, slice_col_lo,
               slice_col_hi, columns):
    """The rays of each (slice, vehicle) pair inside the cone its bounding sphere subtends from the sensor:
    exact for the sphere (grown over rounding), so conservative.

    pair_slice : (P,) int64, the pair's slice; centre_s : (P, 3) float64, sphere centre, sensor frame, metres;
    radius_m : (P,) float64; el_ring, off_ring : (B,) float64, each ring's elevation (ascending) and azimuth
    offset, rad, sin_el_ring, cos_el_ring their sine and cosine; slice_col_lo/hi : (n_slices,) int64, each slice's first and last column.
    Returns spans in pair order: pair, ring, first and last column (S,) int64 (columns lo..hi of the ring).
    """
    P, B, C = len(pair_slice), len(el_ring), columns
    per_rad = C / (2.0 * np.pi)
    ring_lo, ring_hi = np.empty(P, np.int64), np.empty(P, np.int64)
    alpha, el_q, az_q, full = np.empty(P), np.empty(P), np.empty(P), np.empty(P, np.bool_)
    n_spans = 0
    for p in range(P):
        # 1. rings within α in elevation (the great-circle distance is at least the elevation difference)
        x, y, z = centre_s[p, 0], centre_s[p, 1], centre_s[p, 2]
        dist = np.sqrt(x * x + y * y + z * z)
        radius = radius_m[p] * (1.0 + 1e-6) + 1e-4  # margin over rounding
        inside = dist <= radius
        alpha[p] = np.pi / 2 if inside else np.arcsin(min(radius / max(dist, 1e-12), 1.0))
        el_q[p] = np.arcsin(min(max(z / max(dist, 1e-12), -1.0), 1.0))
        az_q[p] = np.arctan2(y, x)
        full[p] = inside or abs(el_q[p]) + alpha[p] >= np.pi / 2 - 1e-9
        ring_lo[p] = 0 if inside else np.searchsorted(el_ring, el_q[p] - alpha[p], side="left")
        ring_hi[p] = B - 1 if inside else np.searchsorted(el_ring, el_q[p] + alpha[p], side="right") - 1
        n_spans += max(ring_hi[p] - ring_lo[p] + 1, 0)
    span_pair, span_ring = np.empty(n_spans, np.int64), np.empty(n_spans, np.int64)
    span_lo, span_hi = np.empty(n_spans, np.int64), np.empty(n_spans, np.int64)
    m = 0
    for p in range(P):
        cos_a, sin_q, cos_q = np.cos(alpha[p]), np.sin(el_q[p]), np.cos(el_q[p])
        lo_s, hi_s = slice_col_lo[pair_slice[p]], slice_col_hi[pair_slice[p]]
        for ring in range(ring_lo[p], ring_hi[p] + 1):
            # 2. the cone's exact azimuth half-width at the ring's elevation,
            #    cos Δθ ≥ (cos α − sin el sin el_q) / (cos el cos el_q)
            half = float(C)
            if not full[p]:
                cos_dt = (cos_a - sin_el_ring[ring] * sin_q) / (cos_el_ring[ring] * cos_q)
                if cos_dt > -1.0:
                    half = np.arccos(min(cos_dt, 1.0)) * per_rad + 1e-3
            centre = (-az_q[p] + off_ring[ring]) * per_rad
            centre += C * np.rint(((lo_s + hi_s) / 2.0 - centre) / C)  # the copy nearest the slice
            lo, hi = lo_s, hi_s
            if half < C / 2.0 - (hi_s - lo_s):
                lo, hi = max(lo_s, np.int64(np.ceil(centre - half))), min(hi_s, np.int64(np.floor(centre + half)))
            if hi >= lo:
                span_pair[m], span_ring[m], span_lo[m], span_hi[m] = p, ring, lo, hi
                m += 1
    return span_pair[:m], span_ring[:m], span_lo[:m], span_hi[:m]


@njit(cache=True, nogil=True)
def template_rays(span_pair, span_ring, span_lo, span_hi, beams, M_pair, o_pair, box_lo_pair, box_hi_pair,
                  dirs_sensor, bg_t_m, max_range_m):
    """The candidate rays of every span that may hit its template, moved into the template frame.

    span_pair, span_ring, span_lo, span_hi : (S,) int64, columns span_lo..span_hi of ring span_ring, pair span_pair
    M_pair      : (P, 9) float32, row-major sensor → template-frame matrix of each pair (S⁻¹Rᵀ R_local_sensor)
    o_pair      : (P, 3) float32, the sensor origin in each pair's template frame
    box_lo_pair, box_hi_pair : (P, 3) float64, the template's bounding box, template frame, grown by a margin
    dirs_sensor : (N, 3) float32 unit ray directions, sensor frame; bg_t_m : (N,) float32 static hit, metres
    max_range_m : float32
    Kept: rays whose segment [0, min(bg_t_m, max_range_m)] meets the box (the others cannot hit the mesh
    inside it). Returns, in span order, ray (m,) int64, pair (m,) int64, o_tpl (m, 3) float32,
    d_tpl (m, 3) float32 (t along it is metres along the sensor ray), tfar_m (m,) float32.
    """
    n_max = 0
    for s in range(len(span_pair)):
        n_max += max(span_hi[s] - span_lo[s] + 1, 0)
    ray = np.empty(n_max, np.int64)
    pair = np.empty(n_max, np.int64)
    o_tpl = np.empty((n_max, 3), np.float32)
    d_tpl = np.empty((n_max, 3), np.float32)
    tfar = np.empty(n_max, np.float32)
    m = 0
    for s in range(len(span_pair)):
        p = span_pair[s]
        M, o, lo, hi = M_pair[p], o_pair[p], box_lo_pair[p], box_hi_pair[p]  # row views, once per span
        for col in range(span_lo[s], span_hi[s] + 1):
            k = col * beams + span_ring[s]
            d0, d1, d2 = dirs_sensor[k, 0], dirs_sensor[k, 1], dirs_sensor[k, 2]
            # float32, left to right, as numpy's d_t[:, i] = M[3i]·d0 + M[3i+1]·d1 + M[3i+2]·d2
            d_tpl[m, 0] = M[0] * d0 + M[1] * d1 + M[2] * d2
            d_tpl[m, 1] = M[3] * d0 + M[4] * d1 + M[5] * d2
            d_tpl[m, 2] = M[6] * d0 + M[7] * d1 + M[8] * d2
            t_far = min(bg_t_m[k], max_range_m)
            if not _meets_box(o, d_tpl[m], lo, hi, np.float64(t_far)):
                continue
            tfar[m] = t_far
            o_tpl[m, 0], o_tpl[m, 1], o_tpl[m, 2] = o[0], o[1], o[2]
            ray[m], pair[m] = k, p
            m += 1
    return ray[:m], pair[:m], o_tpl[:m], d_tpl[:m], tfar[:m]


@njit(cache=True, nogil=True)
def nearest_hits(ray, t_hit_m, slot_of_ray):
    """Per ray, the candidate with the nearest finite hit (the first one on a tie): slot_of_ray[k] = its
    index into the candidates; slot_of_ray must hold −1 for every candidate ray on entry (the caller resets
    it with clear_slots). Returns the number of rays hit."""
    n_hit = 0
    for i in range(len(ray)):
        t = t_hit_m[i]
        if not np.isfinite(t):
            continue
        j = slot_of_ray[ray[i]]
        if j < 0:
            n_hit += 1
            slot_of_ray[ray[i]] = i
        elif t < t_hit_m[j]:
            slot_of_ray[ray[i]] = i
    return n_hit


@njit(cache=True, nogil=True)
def clear_slots(ray, slot_of_ray):
    for i in range(len(ray)):
        slot_of_ray[ray[i]] = -1


@njit(cache=True, nogil=True)
def count_returns(ray, t_hit_m, slot_of_ray, bg_valid, bg_chunk_returns, chunk_bounds, min_range_m, max_range_m):
    """Returns per chunk of rays chunk_bounds[c]:chunk_bounds[c + 1] ((C,) int64): the static ones
    (bg_chunk_returns), changed where a vehicle is nearest (its range decides)."""
    n = bg_chunk_returns.copy()
    for i in range(len(ray)):
        k = ray[i]
        if slot_of_ray[k] == i:
            t = t_hit_m[i]
            n[np.searchsorted(chunk_bounds, k, side="right") - 1] += \
                np.int64(min_range_m <= t <= max_range_m) - np.int64(bg_valid[k])
    return n


@njit(cache=True, nogil=True)
def _vehicle_intensity(reflectivity, cos_inc, r_true, ref_range_m):
    """numpy's clip(REFLECTIVITY[label] · cos · (ref / max(r, ref))², 0, 1), float32 throughout."""
    fall = ref_range_m / max(r_true, ref_range_m)
    x = reflectivity * cos_inc * (fall * fall)
    return min(max(x, np.float32(0.0)), np.float32(1.0))


@njit(cache=True, nogil=True)
def _vehicle_cos_incidence(normal_tpl, d_tpl, inv_scale, i, p):
    """|cos incidence| of candidate i (pair p) on a scaled template's face: Embree's normal Ng and the ray
    d' in the template frame, n ∝ R S⁻¹ Ng and d = R S d' → |Ng·d'| / |S⁻¹ Ng|; numpy's float32 dot over
    its float64 norm."""
    n0, n1, n2 = normal_tpl[i, 0], normal_tpl[i, 1], normal_tpl[i, 2]
    x0, x1, x2 = np.float64(n0) * inv_scale[p, 0], np.float64(n1) * inv_scale[p, 1], np.float64(n2) * inv_scale[p, 2]
    den = np.sqrt((x0 * x0 + x1 * x1) + x2 * x2)
    dot = (n0 * d_tpl[i, 0] + n1 * d_tpl[i, 1]) + n2 * d_tpl[i, 2]  # float32
    return np.float32(abs(dot) / max(den, 1e-30)) if den > 0 else np.float32(0.0)


@njit(cache=True, nogil=True)
def frame_returns(col_lo, col_hi, j_lo, j_hi, out, background, vehicles, dirs_sensor, col_time_s, min_range_m,
                  max_range_m, noise, noise_sigma_m, vehicle_reflectivity, ref_range_m):
    """Returns j_lo:j_hi of the frame, those of columns col_lo:col_hi, in firing order, written into `out`:
    the static background where no vehicle is nearer. Chunks of columns run on separate threads.

    out        : ray (n,) int64 and range_m (n,) float32 (true range plus noise, ≥ 0) (both may be empty:
                 not written), points (n, 3) float32 (range × ray direction, sensor frame), time_s (n,)
                 float32, ring (n,) int16, intensity (n,) float32, label (n,) uint8, instance (n,) int32
    background : t_m (N,) float32, label (N,) uint8, intensity (N,) float32
    vehicles   : slot_of_ray (N,) int32 (the nearest vehicle candidate per ray or −1, nearest_hits); per
                 candidate t_m (m,) float32, pair (m,) int64, Embree's normal (m, 3) float32 and the
                 direction (m, 3) float32, template frame; per pair instance (P,) int32 (the vehicle),
                 inv_scale (P, 3) float64 (vehicle → template); the label of vehicle returns (uint8)
    col_time_s : (C,) float32, each column's firing time; noise : (n,) float32 standard normal draws, or
                 empty for no range noise; min/max_range_m, noise_sigma_m, vehicle_reflectivity,
                 ref_range_m : float32
    """
    ray, range_m, points, time_s, ring, intensity, label, instance = out
    bg_t_m, bg_label, bg_intensity = background
    slot_of_ray, cand_t_m, cand_pair, cand_normal, cand_d_tpl, pair_instance, pair_inv_scale, vehicle_label = \
        vehicles
    beams = len(bg_t_m) // len(col_time_s)
    with_rays, with_noise = len(ray) > 0, len(noise) > 0
    j = j_lo
    for col in range(col_lo, col_hi):
        for b in range(beams):
            k = col * beams + b
            i = slot_of_ray[k]
            t = bg_t_m[k] if i < 0 else cand_t_m[i]
            if not (min_range_m <= t <= max_range_m):
                continue
            if j == j_hi:
                raise IndexError("frame_returns: more returns than counted")
            if i < 0:
                label[j], instance[j], intensity[j] = bg_label[k], -1, bg_intensity[k]
            else:
                p = cand_pair[i]
                cos = _vehicle_cos_incidence(cand_normal, cand_d_tpl, pair_inv_scale, i, p)
                label[j], instance[j] = vehicle_label, pair_instance[p]
                intensity[j] = _vehicle_intensity(vehicle_reflectivity, cos, t, ref_range_m)
            r = t
            if with_noise:
                r = t + noise_sigma_m * noise[j]
                if r < 0:  # numpy's maximum(r, 0) (NaN stays)
                    r = np.float32(0.0)
            if with_rays:
                ray[j], range_m[j] = k, r
            time_s[j], ring[j] = col_time_s[col], b
            points[j, 0], points[j, 1], points[j, 2] = r * dirs_sensor[k, 0], r * dirs_sensor[k, 1], r * dirs_sensor[k, 2]
            j += 1
    if j != j_hi:
        raise IndexError("frame_returns: fewer returns than counted")
