"""Vehicle candidates from foreground points: 26-connected voxel clustering, then one tracked point per
cluster.

Clustering: foreground points are binned into voxels of edge `voxel_m`; occupied voxels that touch (26
neighbours, found by binary search in the sorted voxel keys) are joined by union-find (a numba kernel),
components numbered in the order of their first voxel, as scipy's connected_components numbers them. Points
nearer than one voxel edge are always joined.

The tracked point (the paper leaves it free). A roadside sensor sees a vehicle's near side and top; the
visible-points centroid drifts sideways and up/down as the view changes (front face while approaching,
rear face while leaving), which biases a direction. We track instead:
- along the road: the mean of the cluster's points projected on the travel direction u (drift along u
  does not tilt a direction);
- across the road: the near side, the extreme lateral coordinate facing the sensor. All near-side points
  share it whatever the view, so it is exact for box-sided vehicles;
- vertically: the point is put on the road plane, so vehicle heights and roof/side mixes never enter X.
Before any travel direction is known (bootstrap), the tracked point is the cluster's point nearest to the
sensor horizontally, put on the plane (its lateral coordinate is the near side too, except at long range
where the nearest sample may lie on the front face).

That extreme is the vehicle's only where the vehicle's outline ends there. Seen far up its lane from a
sensor beside a bend, a vehicle shows what sticks out beside the one ahead of it, or beside a pole or a
sign near the sensor, and its extreme is the shadow's edge: up to 1.1 m inside the vehicle 40-80 m out
(measured against SUMO's poses at a 300 m bend's exit). With `occlusion` such a detection is `truncated`
(the tracker leaves it out of the smoothed trajectory): its point lies at an end of its outline, and just
beyond that end a nearer cluster or a nearer static surface (the learned background) covers its direction.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

# `occlusion`: a tracked point within this many degrees of its cluster's end, with a nearer cluster within as
# many degrees beyond that end, lies at the nearer one's shadow (a few columns of a 1024-2048-column sensor:
# a gap of background between the two is seen wider); nearer by this many metres plus this share of the
# point's range (the ground beside a vehicle 100 m out undulates by metres of range from column to column)
OCCLUSION_TOL_DEG = 0.5
OCCLUSION_MARGIN_M = 0.5
OCCLUSION_MARGIN_SHARE = 0.1
OCCLUSION_COLUMNS = 2  # the background's columns looked at beyond a cluster's end (`_hidden_by_background`)

_OFFSETS = np.array(
    [(dx, dy, dz) for dx in (-1, 0, 1) for dy in (-1, 0, 1) for dz in (-1, 0, 1) if (dx, dy, dz) > (0, 0, 0)]
)


def cluster_points(points: np.ndarray, voxel_m: float, axes: np.ndarray | None = None,
                   along_voxel_m: float | None = None) -> np.ndarray:
    """Connected-component labels of points.

    points : (n, 3) float32, sensor frame, metres
    axes   : optional (3, 3) rows (travel direction, across, road normal): voxels are then aligned with the
             road and `along_voxel_m` long. A vehicle's near side, seen at a grazing angle far away, is
             sampled metres apart along the road but never across; vehicles in adjacent lanes are
             ~1.5 m apart across. So voxels are long along the road and narrow across it.
    Returns (n,) int64 labels in [0, n_clusters).
    """
    n = points.shape[0]
    if n == 0:
        return np.zeros(0, np.int64)
    if axes is not None:
        coords = points @ axes.T.astype(np.float32)  # float32, divided by a float64 edge: float64 voxels
        size = np.array([along_voxel_m or voxel_m, voxel_m, voxel_m])
    else:
        coords = points
        size = np.full(3, voxel_m, np.float32)  # a float32 array over a Python float divides in float32
    key, dims = _voxel_keys(np.ascontiguousarray(coords), size)
    offsets = (_OFFSETS[:, 0] * dims[1] + _OFFSETS[:, 1]) * dims[2] + _OFFSETS[:, 2]  # ascending, all > 0
    return _components(key, np.argsort(key), offsets)


@njit(cache=True, nogil=True)
def _voxel_keys(coords, size):
    """(key (n,) int64, dims (3,) int64): voxel key (vx * dims[1] + vy) * dims[2] + vz of each point, the
    voxel indices shifted to start at 1 (a -1 neighbour offset never wraps), and the grid's extent + 2.
    coords (n, 3) float, size (3,) voxel edges (the division is in their common dtype, as numpy's)."""
    n = coords.shape[0]
    vox = np.empty((n, 3), np.int64)
    for i in range(n):
        for a in range(3):
            vox[i, a] = np.int64(np.floor(coords[i, a] / size[a]))
    lo = vox[0].copy()
    hi = vox[0].copy()
    for i in range(n):
        for a in range(3):
            lo[a] = min(lo[a], vox[i, a])
            hi[a] = max(hi[a], vox[i, a])
    dims = hi - lo + 3
    key = np.empty(n, np.int64)
    for i in range(n):
        key[i] = ((vox[i, 0] - lo[0] + 1) * dims[1] + vox[i, 1] - lo[1] + 1) * dims[2] + vox[i, 2] - lo[2] + 1
    return key, dims


@njit(cache=True, nogil=True)
def _components(key, order, offsets):
    """(n,) int64 component of each point: voxels (distinct keys) joined when their keys differ by one of
    the forward neighbour offsets, components numbered by their lowest voxel key (scipy's order over the
    sorted keys). key (n,) int64, order (n,) an argsort of key, offsets (13,) int64 ascending."""
    n = key.size
    ukey = np.empty(n, np.int64)
    voxel = np.empty(n, np.int64)  # voxel (index into ukey) of each point
    m = -1
    for k in range(n):
        i = order[k]
        if m < 0 or key[i] != ukey[m]:
            m += 1
            ukey[m] = key[i]
        voxel[i] = m
    m += 1
    parent = np.arange(m)
    ahead = np.zeros(offsets.size, np.int64)  # per offset, the first voxel whose key may be ukey[i] + off
    for i in range(m):
        for o in range(offsets.size):
            target = ukey[i] + offsets[o]
            j = ahead[o]
            while j < m and ukey[j] < target:  # targets grow with i: each pointer only moves forward
                j += 1
            ahead[o] = j
            if j < m and ukey[j] == target:
                a, b = _root(parent, i), _root(parent, j)
                if a != b:
                    parent[max(a, b)] = min(a, b)
    label = np.full(m, -1, np.int64)
    count = 0
    for i in range(m):
        r = _root(parent, i)
        if label[r] < 0:
            label[r] = count
            count += 1
        label[i] = label[r]
    return label[voxel]


@njit(cache=True, nogil=True)
def _root(parent, i):
    while parent[i] != i:
        parent[i] = parent[parent[i]]  # path halving
        i = parent[i]
    return i


@dataclass(frozen=True)
class Detections:
    """Vehicle candidates of one frame (m of them), sensor frame.

    centroid  : (m, 3) float64, metres, mean of the cluster's points
    t_rel     : (m,) float64, seconds since the frame's first firing, mean firing time of the cluster
    nearest   : (m, 3) float64, bootstrap tracked point (horizontally nearest point, on the road plane)
    near_side : (m, 3) float64 or None, tracked point w.r.t. a known travel direction (module docstring)
    n_points  : (m,) int64
    truncated : (m,) bool, the cluster touches the first or last beam: the field of view cuts it (a
                vehicle right below the sensor shows only part of its roof), or (with `occlusion`) a nearer
                cluster or static surface hides the rays just beyond its tracked point: either way that
                point is an edge of what is seen, not of the vehicle
    side_heading, side_across : (m, 3) float64 or None, the unit in-plane directions along and across which
                 the near side was measured (the heading given, the road normal × it)
    side_along : (m,) float64 or None, metres: how far along the heading the near side's band of points lies
                 from the near-side point (the cluster's mean); a vehicle turned by θ from that heading has
                 its side θ·side_along off the point there (`calib.tracking.Track.smoothed` takes it out)
    """

    centroid: np.ndarray
    t_rel: np.ndarray
    nearest: np.ndarray
    near_side: np.ndarray | None
    n_points: np.ndarray
    truncated: np.ndarray
    side_heading: np.ndarray | None = None
    side_across: np.ndarray | None = None
    side_along: np.ndarray | None = None

    @property
    def count(self) -> int:
        return int(self.n_points.size)

    @staticmethod
    def empty() -> Detections:
        z = np.zeros((0, 3))
        return Detections(z, np.zeros(0), z, None, np.zeros(0, np.int64), np.zeros(0, bool))


def describe_clusters(
    points: np.ndarray,
    t_rel: np.ndarray,
    labels: np.ndarray,
    normal: np.ndarray,
    d: float,
    u: np.ndarray | None,
    min_points: int,
    max_extent_m: float,
    min_height_m: float,
    ring: np.ndarray | None = None,
    n_rings: int = 0,
    side_band_m: float = 0.0,
    heading=None,
    straight: bool = False,
    occlusion: bool = False,
    background=None,
) -> Detections:
    """One tracked point per cluster that looks like a vehicle.

    points : (n, 3) float32 sensor frame, metres; t_rel : (n,) float32 s; labels : (n,) int64 (< 0 ignored)
    normal, d : the road plane n·p + d = 0 (n unit, up); u : (3,) in-plane travel direction or None
    A cluster is kept with ≥ min_points points, extent ≤ max_extent_m, and top ≥ min_height_m above road.
    ring : (n,) int beam of each point (or None), n_rings : beams of the sensor, for `truncated`.
    side_band_m : the near side is the median lateral coordinate of the points within this band of the
    extreme one (0: the extreme itself).
    heading : optional callable, (m, 3) positions → (m, 3) unit in-plane travel directions there (the
    road model's tangent); without it every cluster is measured across u.
    straight : the road is straight (every vehicle's side runs along u): the band shrinks with the share of
    range noise that goes across the road.
    occlusion : a cluster whose tracked point lies at an end of its outline (in azimuth) with a nearer
    cluster just beyond it is `truncated`: a vehicle seen along its lane behind another shows only what
    sticks out beside it, and its near side is the shadow's edge (module docstring).
    background : optional with occlusion, (ranges (rings, columns) float32, pixel (n,) int64): the learned
    static background's range per pixel (-inf: never hit) and each point's flat pixel (< 0: none): a pole or
    a sign nearer than a vehicle hides it like a nearer vehicle does.
    """
    order = _by_label(labels)  # the points with a label, by label (stable)
    if order.size == 0:
        return Detections.empty()
    p, lab, t = points[order].astype(np.float64), labels[order], t_rel[order].astype(np.float64)
    rg = None if ring is None else ring[order]
    starts = np.flatnonzero(np.concatenate([[True], lab[1:] != lab[:-1]]))
    counts = np.diff(np.append(starts, lab.size))
    lo = np.minimum.reduceat(p, starts, axis=0)
    hi = np.maximum.reduceat(p, starts, axis=0)
    p_n = p @ normal
    height = p_n + d  # above the road plane
    top = np.maximum.reduceat(height, starts)
    ok = (counts >= min_points) & (np.max(hi - lo, axis=1) <= max_extent_m) & (top >= min_height_m)
    if not np.any(ok):
        return Detections.empty()
    seg = np.repeat(np.arange(starts.size), counts)  # cluster slot of each sorted point
    centroid = np.add.reduceat(p, starts, axis=0) / counts[:, None]
    t_mean = np.add.reduceat(t, starts) / counts
    # bootstrap: horizontally nearest point, dropped onto the road plane
    k = _horizontally_nearest(p, p_n, normal, starts)
    nearest = p[k] - height[k, None] * normal
    near_side = side_heading = side_across = side_along = None
    if u is not None:
        # each cluster measured across its own travel direction where the road's shape is known (on a
        # bend a vehicle is turned against the overall X, and its near corner, not its side, would be the
        # extreme: half its length times the turn)
        uc = np.broadcast_to(u, centroid.shape) if heading is None else heading(centroid)
        wc = np.column_stack([normal[1] * uc[:, 2] - normal[2] * uc[:, 1], normal[2] * uc[:, 0] - normal[0] * uc[:, 2],
                              normal[0] * uc[:, 1] - normal[1] * uc[:, 0]])  # normal × uc (np.cross: 3× the time)
        # q: lateral distance towards the sensor's side of the cluster; the near side is its low end. Its
        # minimum is pulled towards the sensor by range noise, the more the more points (abeam); the
        # median of the points within side_band_m of it is not (side points spread evenly about it)
        c_w = np.einsum("ij,ij->i", centroid, wc)  # the centroid's offset across the travel direction
        sign = np.where(c_w >= 0.0, 1.0, -1.0)
        along, q = _along_and_q(p, np.ascontiguousarray(uc), wc, sign, seg)
        band = np.full(starts.size, side_band_m)
        if straight:
            # every vehicle runs along u: the band need only hold the range noise's share across the road,
            # |w · ray|. Far away the ray grazes the side, its noise hardly moves q, and the full band takes
            # in the rear (or front) face, whose points spread evenly over it and pull the median inwards
            # (+12 mm at 75 m on paper_table)
            across = np.abs(c_w) / np.linalg.norm(centroid, axis=1)
            band *= across
        q_lo, q_hi, band_along = _band_middle(q, along, starts, band)
        k = _segment_argmin(q, starts)  # the near side's extreme point
        along = np.add.reduceat(along, starts) / counts
        lat_side = sign * 0.5 * (q_lo + q_hi)
        near_side = -d * normal + along[:, None] * uc + lat_side[:, None] * wc
        side_heading, side_across, side_along = uc, wc, band_along - along
    if rg is None or n_rings < 2:
        truncated = np.zeros(starts.size, bool)
    else:
        truncated = (np.minimum.reduceat(rg, starts) == 0) | (np.maximum.reduceat(rg, starts) == n_rings - 1)
    if occlusion:
        truncated = truncated | _occluded(p, starts, k, np.radians(OCCLUSION_TOL_DEG), OCCLUSION_MARGIN_M,
                                          OCCLUSION_MARGIN_SHARE)
        if background is not None:
            ranges, pixel = background
            truncated = truncated | _hidden_by_background(
                np.ascontiguousarray(pixel[order], np.int64), starts, k, ranges, OCCLUSION_COLUMNS,
                OCCLUSION_MARGIN_M, OCCLUSION_MARGIN_SHARE, np.linalg.norm(p[k], axis=1))
    sel = np.flatnonzero(ok)
    return Detections(
        centroid=centroid[sel],
        t_rel=t_mean[sel],
        nearest=nearest[sel],
        near_side=None if near_side is None else near_side[sel],
        n_points=counts[sel].astype(np.int64),
        truncated=truncated[sel],
        side_heading=None if side_heading is None else np.ascontiguousarray(side_heading[sel]),
        side_across=None if side_across is None else side_across[sel],
        side_along=None if side_along is None else side_along[sel],
    )


def _by_label(labels: np.ndarray) -> np.ndarray:
    """(k,) int64 indices of the labels ≥ 0, sorted by label, stable (= argsort(kind="stable") of them)."""
    top = int(labels.max(initial=-1))
    if top > 4 * labels.size + 1024:  # sparse labels (an oracle's instance ids): a comparison sort
        keep = np.flatnonzero(labels >= 0)
        return keep[np.argsort(labels[keep], kind="stable")]
    return _counting_sort(labels, top + 1)


@njit(cache=True, nogil=True)
def _counting_sort(labels, n_labels):
    start = np.zeros(n_labels + 1, np.int64)
    for lab in labels:
        if lab >= 0:
            start[lab + 1] += 1
    for k in range(n_labels):
        start[k + 1] += start[k]
    order = np.empty(start[n_labels], np.int64)
    for i in range(labels.size):
        lab = labels[i]
        if lab >= 0:
            order[start[lab]] = i
            start[lab] += 1
    return order


@njit(cache=True, nogil=True)
def _horizontally_nearest(p, p_n, normal, starts):
    """(m,) index of the first point of each segment [starts[k], starts[k+1]) with the least squared
    horizontal distance |p - (p·n) n|² (p_n = p·n). p (n, 3) float64."""
    m = starts.size
    out = np.empty(m, np.int64)
    for k in range(m):
        end = starts[k + 1] if k + 1 < m else p.shape[0]
        best, best_rho = -1, 0.0
        for i in range(starts[k], end):
            h0 = p[i, 0] - p_n[i] * normal[0]
            h1 = p[i, 1] - p_n[i] * normal[1]
            h2 = p[i, 2] - p_n[i] * normal[2]
            rho = _dot3(h0, h1, h2, h0, h1, h2)
            if best < 0 or rho < best_rho:
                best, best_rho = i, rho
        out[k] = best
    return out


@njit(cache=True, nogil=True)
def _along_and_q(p, uc, wc, sign, seg):
    """Per point: along = p · uc[seg] and q = (p · wc[seg]) sign[seg].
    p (n, 3) float64; uc, wc (m, 3) per cluster; sign (m,); seg (n,) cluster of each point."""
    n = p.shape[0]
    along = np.empty(n)
    q = np.empty(n)
    for i in range(n):
        c = seg[i]
        along[i] = _dot3(p[i, 0], p[i, 1], p[i, 2], uc[c, 0], uc[c, 1], uc[c, 2])
        q[i] = _dot3(p[i, 0], p[i, 1], p[i, 2], wc[c, 0], wc[c, 1], wc[c, 2]) * sign[c]
    return along, q


@njit(cache=True, nogil=True)
def _dot3(a0, a1, a2, b0, b1, b2):
    """a · b in float64 as numpy's einsum("ij,ij->i") sums three terms (its SIMD pairs the outer two), so
    the tracked points stay those of the numpy code this replaced, to the bit."""
    return (a0 * b0 + a2 * b2) + a1 * b1


@njit(cache=True, nogil=True)
def _segment_argmin(q, starts):
    """Per segment [starts[k], starts[k+1]) of q: the index (into q) of its first minimum."""
    m = starts.size
    out = np.empty(m, np.int64)
    for k in range(m):
        end = starts[k + 1] if k + 1 < m else q.size
        out[k] = starts[k] + np.argmin(q[starts[k]:end])
    return out


@njit(cache=True, nogil=True)
def _occluded(p, starts, ext, tol_rad, margin_m, margin_share):
    """(m,) bool per cluster (segments of p (n, 3) at starts): its point ext[k] lies within tol_rad of an
    end of the cluster's azimuth interval, and just beyond that end (within tol_rad) a nearer cluster covers
    the point's elevation: the end is the nearer one's shadow, not the vehicle's outline. Nearer: the other
    cluster's nearest point lies margin_m plus margin_share of the point's range nearer (horizontally).
    Azimuths are taken about each cluster's first point (no wrap at ±π)."""
    m = starts.size
    ref = np.empty(m)
    lo = np.empty(m)
    hi = np.empty(m)
    el_lo = np.empty(m)
    el_hi = np.empty(m)
    near = np.empty(m)
    for k in range(m):
        end = starts[k + 1] if k + 1 < m else p.shape[0]
        rx, ry = p[starts[k], 0], p[starts[k], 1]
        ref[k] = np.arctan2(ry, rx)
        # tangents of the angles, not the angles (an arctan per point cost as much as the detection): the
        # azimuth about the first point's is monotonic in cross / dot while within 90° of it
        t_lo, t_hi, z_lo, z_hi, near[k] = np.inf, -np.inf, np.inf, -np.inf, np.inf
        wide = False
        for i in range(starts[k], end):
            x, y = p[i, 0], p[i, 1]
            dot = rx * x + ry * y
            rho = np.sqrt(x * x + y * y)
            if dot <= 0.0 or rho <= 0.0:
                wide = True  # a cluster around the sensor's foot: beyond 90°
                break
            t = (rx * y - ry * x) / dot
            ez = p[i, 2] / rho
            t_lo, t_hi = min(t_lo, t), max(t_hi, t)
            z_lo, z_hi = min(z_lo, ez), max(z_hi, ez)
            near[k] = min(near[k], rho)
        if wide:  # its angles, one by one
            lo[k], hi[k], el_lo[k], el_hi[k], near[k] = np.inf, -np.inf, np.inf, -np.inf, np.inf
            for i in range(starts[k], end):
                a = (np.arctan2(p[i, 1], p[i, 0]) - ref[k] + np.pi) % (2.0 * np.pi) - np.pi
                rho = np.hypot(p[i, 0], p[i, 1])
                e = np.arctan2(p[i, 2], rho)
                lo[k], hi[k] = min(lo[k], a), max(hi[k], a)
                el_lo[k], el_hi[k] = min(el_lo[k], e), max(el_hi[k], e)
                near[k] = min(near[k], rho)
        else:
            lo[k], hi[k], el_lo[k], el_hi[k] = np.arctan(t_lo), np.arctan(t_hi), np.arctan(z_lo), np.arctan(z_hi)
    out = np.zeros(m, np.bool_)
    for k in range(m):
        q = ext[k]
        r_e = np.hypot(p[q, 0], p[q, 1])
        e_e = np.arctan2(p[q, 2], r_e)
        a_e = (np.arctan2(p[q, 1], p[q, 0]) - ref[k] + np.pi) % (2.0 * np.pi) - np.pi
        for side in (-1.0, 1.0):
            edge = lo[k] if side < 0 else hi[k]
            if side * (edge - a_e) > tol_rad:
                continue  # the point is inside the outline: what hides the end does not hide it
            w0 = min(edge, edge + side * tol_rad)  # the window beyond the end, about ref[k]
            w1 = max(edge, edge + side * tol_rad)
            for j in range(m):
                if j == k or near[j] > r_e - margin_m - margin_share * r_e:
                    continue
                if not (el_lo[j] - tol_rad <= e_e <= el_hi[j] + tol_rad):
                    continue
                shift = (ref[j] - ref[k] + np.pi) % (2.0 * np.pi) - np.pi  # j's interval about ref[k]
                if lo[j] + shift <= w1 and hi[j] + shift >= w0:
                    out[k] = True
        # (both ends are looked at: a point at a narrow cluster's either end)
    return out


@njit(cache=True, nogil=True)
def _hidden_by_background(pixel, starts, ext, ranges, beyond, margin_m, margin_share, range_ext):
    """(m,) bool per cluster c (segments of pixel (n,) at starts): its point ext[c] lies within `beyond`
    columns of an end of the cluster's columns (over all its rings), and on the point's ring one of the
    `beyond` columns past that end holds a background surface (ranges (rings, columns)) nearer than the
    point (range_ext (m,)) by margin_m plus margin_share of its range."""
    m = starts.size
    n_cols = ranges.shape[1]
    half = n_cols // 2
    out = np.zeros(m, np.bool_)
    for c in range(m):
        pe = pixel[ext[c]]
        if pe < 0:
            continue
        ring, col = pe // n_cols, pe % n_cols
        end = starts[c + 1] if c + 1 < m else pixel.size
        lo, hi = 0, 0
        for i in range(starts[c], end):
            if pixel[i] >= 0:
                d = ((pixel[i] % n_cols) - col + half) % n_cols - half
                lo = min(lo, d)
                hi = max(hi, d)
        limit = range_ext[c] - margin_m - margin_share * range_ext[c]
        for side, edge in ((-1, lo), (1, hi)):
            if abs(edge) > beyond:
                continue
            for j in range(1, beyond + 1):
                v = ranges[ring, (col + edge + side * j) % n_cols]
                if np.isfinite(v) and v < limit:
                    out[c] = True
    return out


@njit(cache=True, nogil=True)
def _band_middle(q, along, starts, band_m):
    """Per segment [starts[k], starts[k+1]) of q: the two middle values (equal for an odd count) of the
    values within band_m[k] of the segment's minimum (q <= min + band_m[k]), i.e. the median's two halves,
    and the mean of `along` over those values' points. band_m (m,) one band per segment."""
    m = starts.size
    q_lo = np.empty(m)
    q_hi = np.empty(m)
    a_band = np.empty(m)
    for k in range(m):
        end = starts[k + 1] if k + 1 < m else q.size
        seg = q[starts[k]:end]
        inside = seg <= seg.min() + band_m[k]
        near = np.sort(seg[inside])
        q_lo[k] = near[(near.size - 1) // 2]
        q_hi[k] = near[near.size // 2]
        a_band[k] = along[starts[k]:end][inside].mean()
    return q_lo, q_hi, a_band
