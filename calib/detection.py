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
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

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
                vehicle right below the sensor shows only part of its roof), so its tracked point is off
    """

    centroid: np.ndarray
    t_rel: np.ndarray
    nearest: np.ndarray
    near_side: np.ndarray | None
    n_points: np.ndarray
    truncated: np.ndarray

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
    near_side = None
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
        along = np.add.reduceat(along, starts) / counts
        band = np.full(starts.size, side_band_m)
        if straight:
            # every vehicle runs along u: the band need only hold the range noise's share across the road,
            # |w · ray|. Far away the ray grazes the side, its noise hardly moves q, and the full band takes
            # in the rear (or front) face, whose points spread evenly over it and pull the median inwards
            # (+12 mm at 75 m on paper_table)
            across = np.abs(c_w) / np.linalg.norm(centroid, axis=1)
            band *= across
        q_lo, q_hi = _band_middle(q, starts, band)
        lat_side = sign * 0.5 * (q_lo + q_hi)
        near_side = -d * normal + along[:, None] * uc + lat_side[:, None] * wc
    if rg is None or n_rings < 2:
        truncated = np.zeros(starts.size, bool)
    else:
        truncated = (np.minimum.reduceat(rg, starts) == 0) | (np.maximum.reduceat(rg, starts) == n_rings - 1)
    sel = np.flatnonzero(ok)
    return Detections(
        centroid=centroid[sel],
        t_rel=t_mean[sel],
        nearest=nearest[sel],
        near_side=None if near_side is None else near_side[sel],
        n_points=counts[sel].astype(np.int64),
        truncated=truncated[sel],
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
def _band_middle(q, starts, band_m):
    """Per segment [starts[k], starts[k+1]) of q: the two middle values (equal for an odd count) of the
    values within band_m[k] of the segment's minimum (q <= min + band_m[k]), i.e. the median's two halves.
    band_m (m,) one band per segment."""
    m = starts.size
    q_lo = np.empty(m)
    q_hi = np.empty(m)
    for k in range(m):
        seg = q[starts[k]:starts[k + 1] if k + 1 < m else q.size]
        near = np.sort(seg[seg <= seg.min() + band_m[k]])
        q_lo[k] = near[(near.size - 1) // 2]
        q_hi[k] = near[near.size // 2]
    return q_lo, q_hi
