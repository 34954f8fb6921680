"""The road plane: the paper's RANSAC (K iterations, inlier threshold, refit on all inliers), vectorised,
beside a plain-loop reference that must agree with it on the same data and seed.

Only planes whose normal is within `max_tilt_deg` of the sensor's z axis are hypotheses, so walls,
barriers and embankments steeper than the allowed mount tilt are never the road; among the rest the one
with most inliers (the dominant near-horizontal surface) wins. Normals point up (positive sensor z).
Planes are n·p + d = 0 with n a unit vector.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit


@dataclass(frozen=True)
class Plane:
    normal: np.ndarray  # (3,) float64 unit, positive z
    d: float  # metres
    inliers: np.ndarray  # (n,) bool over the fitted points


def _finish(points, normal, d, threshold_m, cos_tilt) -> Plane | None:
    # refit on all inliers, twice (the second pass drops the hypothesis' own noise): the least-squares
    # plane through them is the smallest principal axis of their scatter
    for _ in range(2):
        count, centre, scatter = _inlier_scatter(points, normal, d, threshold_m)
        if count < 3:
            return None
        _, vec = np.linalg.eigh(scatter)
        normal = vec[:, 0] if vec[2, 0] >= 0 else -vec[:, 0]
        d = float(-normal @ centre)
    if normal[2] < cos_tilt:
        return None
    return Plane(normal, d, np.abs(points @ normal + d) < threshold_m)


@njit(cache=True, nogil=True)
def _inlier_scatter(points, normal, d, threshold_m):
    """Of the points (n, 3) float64 within threshold_m of the plane (normal (3,), d): (count, centre (3,),
    scatter (3, 3) about the centre), in two passes (np.cov's overhead was most of a fit)."""
    nx, ny, nz = normal[0], normal[1], normal[2]
    count = 0
    s = np.zeros(3)
    for i in range(points.shape[0]):
        x, y, z = points[i, 0], points[i, 1], points[i, 2]
        if abs(x * nx + y * ny + z * nz + d) < threshold_m:
            count += 1
            s[0] += x
            s[1] += y
            s[2] += z
    c = s / max(count, 1)
    m = np.zeros((3, 3))
    for i in range(points.shape[0]):
        x, y, z = points[i, 0], points[i, 1], points[i, 2]
        if abs(x * nx + y * ny + z * nz + d) < threshold_m:
            v = (x - c[0], y - c[1], z - c[2])
            for a in range(3):
                for b in range(3):
                    m[a, b] += v[a] * v[b]
    return count, c, m


def ransac_plane(
    points: np.ndarray, iterations: int, threshold_m: float, max_tilt_deg: float, rng: np.random.Generator
) -> Plane | None:
    """Vectorised RANSAC: all K hypotheses at once.

    points : (n, 3) float64, sensor frame, metres. Draws rng.integers(0, n, (K, 3)) once.
    """
    n = points.shape[0]
    if n < 3:
        return None
    idx = rng.integers(0, n, size=(iterations, 3))
    a, b, c = points[idx[:, 0]], points[idx[:, 1]], points[idx[:, 2]]
    nrm = np.cross(b - a, c - a)
    length = np.linalg.norm(nrm, axis=1)
    ok = length > 1e-9
    nrm = nrm / np.where(ok, length, 1.0)[:, None]
    nrm *= np.where(nrm[:, 2] < 0, -1.0, 1.0)[:, None]
    cos_tilt = np.cos(np.radians(max_tilt_deg))
    ok &= nrm[:, 2] >= cos_tilt
    if not np.any(ok):
        return None
    d = -np.einsum("ij,ij->i", nrm, a)
    counts = _inlier_counts(points, nrm, d, threshold_m)
    counts[~ok] = -1
    best = int(np.argmax(counts))
    return _finish(points, nrm[best], float(d[best]), threshold_m, cos_tilt)


@njit(cache=True, nogil=True)
def _inlier_counts(points, nrm, d, threshold_m):
    """(K,) int64: per hypothesis k (nrm (K, 3), d (K,)), the points (n, 3) float64 with
    |nrm[k]·p + d[k]| < threshold_m, in one pass (no (n, K) distance matrix); the hypotheses' components
    in contiguous rows, so the inner loop over them is vectorised."""
    nx, ny, nz = nrm[:, 0].copy(), nrm[:, 1].copy(), nrm[:, 2].copy()
    K = nrm.shape[0]
    counts = np.zeros(K, np.int64)
    for i in range(points.shape[0]):
        x, y, z = points[i, 0], points[i, 1], points[i, 2]
        for k in range(K):
            counts[k] += abs(x * nx[k] + y * ny[k] + z * nz[k] + d[k]) < threshold_m
    return counts


def ransac_plane_reference(
    points: np.ndarray, iterations: int, threshold_m: float, max_tilt_deg: float, rng: np.random.Generator
) -> Plane | None:
    """The same algorithm as a plain loop over hypotheses and points, with its own refit (for tests)."""
    n = points.shape[0]
    if n < 3:
        return None
    idx = rng.integers(0, n, size=(iterations, 3))
    cos_tilt = np.cos(np.radians(max_tilt_deg))
    pts = points.tolist()
    best_count, best = -1, None
    for k in range(iterations):
        a, b, c = (pts[i] for i in idx[k])
        u = [b[j] - a[j] for j in range(3)]
        v = [c[j] - a[j] for j in range(3)]
        nx, ny, nz = u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]
        length = (nx * nx + ny * ny + nz * nz) ** 0.5
        if length <= 1e-9:
            continue
        s = -1.0 if nz < 0 else 1.0
        nx, ny, nz = s * nx / length, s * ny / length, s * nz / length
        if nz < cos_tilt:
            continue
        d = -(nx * a[0] + ny * a[1] + nz * a[2])
        count = sum(1 for p in pts if abs(nx * p[0] + ny * p[1] + nz * p[2] + d) < threshold_m)
        if count > best_count:
            best_count, best = count, (np.array([nx, ny, nz]), d)
    if best is None:
        return None
    return _finish_reference(points, best[0], best[1], threshold_m, cos_tilt)


def _finish_reference(points, normal, d, threshold_m, cos_tilt) -> Plane | None:
    """`_finish` written independently for the reference: the refit is the last right-singular vector of
    the centred inliers (SVD), not the eigenvector of their covariance."""
    for _ in range(2):
        mask = np.array([abs(float(p @ normal) + d) < threshold_m for p in points])
        if np.count_nonzero(mask) < 3:
            return None
        q = points[mask]
        centre = q.sum(axis=0) / q.shape[0]
        normal = np.linalg.svd(q - centre, full_matrices=False)[2][-1]
        if normal[2] < 0:
            normal = -normal
        d = -float(normal @ centre)
    if normal[2] < cos_tilt:
        return None
    return Plane(normal, d, np.array([abs(float(p @ normal) + d) < threshold_m for p in points]))


class GroundModel:
    """The road plane accumulated over fits (running scatter sums: bounded), with jump detection.

    A fit agrees with the current plane when the current plane still explains ≥ 80 % of the best
    hypothesis' inlier count; its inliers then join the sums. Two disagreeing fits in a row whose plane
    differs by more than `jump_deg` (or by more than the threshold in height) are a jump: the mount moved.
    """

    def __init__(self, iterations, threshold_m, max_tilt_deg, jump_deg, rng: np.random.Generator):
        self.iterations, self.threshold_m, self.max_tilt_deg = iterations, threshold_m, max_tilt_deg
        self.jump_deg = jump_deg
        self.rng = rng
        self.reset()

    def reset(self) -> None:
        self.normal: np.ndarray | None = None
        self.d = 0.0
        self._n, self._s, self._ss = 0, np.zeros(3), np.zeros((3, 3))
        self._streak = 0
        self.last_inliers = np.zeros((0, 3), np.float32)

    def _accumulate(self, q: np.ndarray) -> None:
        self._n += q.shape[0]
        self._s += q.sum(axis=0)
        self._ss += q.T @ q
        c = self._s / self._n
        _, vec = np.linalg.eigh(self._ss / self._n - np.outer(c, c))
        n = vec[:, 0]
        self.normal = n if n[2] >= 0 else -n
        self.d = float(-self.normal @ c)

    def sigma_deg(self) -> float:
        """Rough 1-sigma angular error of the normal, degrees."""
        if self._n < 3:
            return 180.0
        c = self._s / self._n
        w = np.linalg.eigvalsh(self._ss / self._n - np.outer(c, c))
        return float(np.degrees(np.sqrt(max(w[0], 0.0) / (self._n * max(w[1], 1e-12)))))

    def fit(self, points: np.ndarray) -> bool:
        """One RANSAC fit on background points (k, 3) float64. Returns True when the plane jumped."""
        plane = ransac_plane(points, self.iterations, self.threshold_m, self.max_tilt_deg, self.rng)
        if plane is None:
            return False
        if self.normal is None:
            self.last_inliers = points[plane.inliers].astype(np.float32)
            self._accumulate(points[plane.inliers])
            return False
        cur = np.abs(points @ self.normal + self.d) < self.threshold_m
        if np.count_nonzero(cur) >= 0.8 * np.count_nonzero(plane.inliers):
            self._streak = 0
            self.last_inliers = points[cur].astype(np.float32)
            self._accumulate(points[cur])
            return False
        tilt = np.degrees(np.arccos(np.clip(plane.normal @ self.normal, -1.0, 1.0)))
        if tilt <= self.jump_deg and abs(plane.d - self.d) <= self.threshold_m:
            return False  # the same plane, a worse sample
        self._streak += 1
        if self._streak < 2:
            return False
        self.reset()
        self.last_inliers = points[plane.inliers].astype(np.float32)
        self._accumulate(points[plane.inliers])
        return True
