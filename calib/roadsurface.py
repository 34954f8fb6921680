"""The surface of the carriageway under the traffic, as a quadratic height field, and its normal at the
reference lane's station (the centreline calibrator's Z).

A plane over the road model's window is the road's mean tilt there, not its normal at the station: a
banking run-in twists the surface (cross slope linear along the road: an s·l term), a crest or a sag bends
it (s²). So the surface is a height field h(s, l) = a + b s + c l + d s l + e s² over the road plane, in a
frame (s along the road model's tangent, l across, h along the ground normal) frozen when the surface
starts (the estimate moves by fractions of a degree after that, which the terms absorb). No l² term: the
band under the traffic is a few metres wide, where a cross-section curvature is not measurable and would
only take up the kerb. Its least-squares normal equations are running sums (bounded state), and the
normal is the gradient's at the reference point.

Which points are the carriageway: ground points within the road model's window, inside the lateral band
the +X traffic occupies; then, once the surface rests on enough points, those within `gate_m` of it (a
verge, the terrain beyond a kerb or the other carriageway of a crown are not the road even when the band
reaches them); before that, one RANSAC plane's inliers per frame.
"""

from __future__ import annotations

import numpy as np

from calib.frame import cross3
from calib.ground import ransac_plane

_SCALE_M = 50.0  # monomials in units of 50 m: the normal equations stay well conditioned
T_ENTER = 4.0  # |t| a twist or bend term needs to stay in the surface


def _monomials(s: np.ndarray, l: np.ndarray) -> np.ndarray:
    """(n, 5) columns 1, s, l, s·l, s² of road-plane coordinates scaled by 1/_SCALE_M."""
    u, v = s / _SCALE_M, l / _SCALE_M
    return np.column_stack([np.ones_like(u), u, v, u * v, u * u])


class RoadSurface:
    """Running normal equations of the carriageway's height field; `normal_at(p)` its unit normal."""

    def __init__(self, height_m: float = 0.3, min_points: int = 400, inlier_m: float = 0.03,
                 gate_m: float = 0.04, seed: int = 0) -> None:
        self.height_m = height_m
        self.min_points = min_points
        self.inlier_m = inlier_m
        self.gate_m = gate_m
        self.rng = np.random.default_rng(seed)
        self.reset()

    def reset(self) -> None:
        self._n = 0
        self._ata = np.zeros((5, 5))
        self._atz = np.zeros(5)
        self._zz = 0.0
        self._coef: np.ndarray | None = None
        self._cov: np.ndarray | None = None  # (5, 5) the coefficients' covariance (0 off the kept terms)
        self._axes: np.ndarray | None = None  # (3, 3) rows s, l, h of the frozen frame, sensor frame
        self._missed = 0  # frames in a row whose candidates mostly missed the surface

    @property
    def ready(self) -> bool:
        return self._coef is not None

    def add(self, points: np.ndarray, fit, normal: np.ndarray, d: float, band: tuple[float, float] | None,
            window_m: float) -> None:
        """points (k, 3) float64 sensor frame; fit : the road model's RoadFit (its shape bends the band);
        normal (3,) unit, d : the RANSAC ground plane; band : (lo, hi) lateral offsets of the +X traffic
        from the fitted shape, metres, or None."""
        if band is None:
            return
        s, h = points @ fit.x, points @ normal + d
        lat = fit.offset(points)
        m = (np.abs(h) < self.height_m) & (np.abs(s) <= window_m) & (lat >= band[0]) & (lat <= band[1])
        q = points[m]
        if q.shape[0] < 10:
            return
        if self._axes is None:
            self._axes = np.vstack([fit.x, fit.y, cross3(fit.x, fit.y)])
        if self._coef is not None:
            r = q @ self._axes.T
            near = np.abs(r[:, 2] - _monomials(r[:, 0], r[:, 1]) @ self._coef) < self.gate_m
            # a surface that most of the carriageway's points miss is wrong (an early frame's plane was
            # not the road): frames in a row like that start it again
            self._missed = self._missed + 1 if np.count_nonzero(near) < 0.5 * near.size else 0
            if self._missed >= 3:
                self.reset()
                return
            q = q[near]
        else:
            plane = ransac_plane(q, 50, self.inlier_m, 45.0, self.rng)
            if plane is None:
                return
            q = q[plane.inliers]
        if q.shape[0] < 3:
            return
        r = q @ self._axes.T
        A = _monomials(r[:, 0], r[:, 1])
        self._ata += A.T @ A
        self._atz += A.T @ r[:, 2]
        self._zz += float(r[:, 2] @ r[:, 2])
        self._n += q.shape[0]
        if self._n >= self.min_points:
            self._coef, self._cov = self._solve()

    def _solve(self) -> tuple[np.ndarray | None, np.ndarray | None]:
        """(coefficients (5,), their covariance (5, 5)), the kept ones' from the residual variance: the plane
        terms always; the twist (s·l) and bend (s²) terms only where the points show them
        (|t| > T_ENTER): ground seen on one side of the station only (a pitched mount) would otherwise
        extrapolate range noise into the normal at the station."""
        terms = [0, 1, 2, 3] + ([4] if self._bend_separable() else [])
        while True:
            M = self._ata[np.ix_(terms, terms)]
            if np.linalg.cond(M) > 1e12:
                return self._coef, self._cov
            c = np.linalg.solve(M, self._atz[terms])
            sse = max(self._zz - 2.0 * c @ self._atz[terms] + c @ M @ c, 0.0)
            cov = np.linalg.inv(M) * sse / max(self._n - len(terms), 1)
            t = np.abs(c) / np.maximum(np.sqrt(np.diag(cov)), 1e-300)
            weak = [(t[i], k) for i, k in enumerate(terms) if k >= 3 and t[i] < T_ENTER]
            if not weak:
                coef, full = np.zeros(5), np.zeros((5, 5))
                coef[terms] = c
                full[np.ix_(terms, terms)] = cov
                return coef, full
            terms.remove(min(weak)[1])

    def _bend_separable(self) -> bool:
        """Whether the bend term (s²) leaves the cross slope measurable: it may not inflate the cross slope's
        variance more than tenfold (ground seen only near |s| = 23 m from a 12 m pole makes s² a constant
        that trades with the intercept and the cross slope, and the roll follows it)."""
        A = self._ata
        plane, bent = [0, 1, 2], [0, 1, 2, 4]
        if np.linalg.cond(A[np.ix_(bent, bent)]) > 1e12:
            return False
        var_plane = np.linalg.inv(A[np.ix_(plane, plane)])[2, 2]
        var_bent = np.linalg.inv(A[np.ix_(bent, bent)])[2, 2]
        return bool(var_bent <= 10.0 * var_plane)

    def normal_sigma_deg(self, p: np.ndarray) -> float:
        """1-sigma of `normal_at(p)`, degrees, p (3,) sensor frame: from the fit's residual variance, both
        slopes at p (0.0 before the surface is ready)."""
        if self._coef is None:
            return 0.0
        u, v = (self._axes[:2] @ p) / _SCALE_M
        rows = np.array([[0.0, 1.0, 0.0, v, 2.0 * u], [0.0, 0.0, 1.0, u, 0.0]]) / _SCALE_M  # d/ds, d/dl
        cov = self._cov
        return float(np.degrees(np.sqrt(max(np.trace(rows @ cov @ rows.T), 0.0))))

    def normal_at(self, p: np.ndarray) -> np.ndarray | None:
        """(3,) unit upward normal of the surface above the sensor-frame point p (3,), or None before the
        surface is ready."""
        if self._coef is None:
            return None
        c = self._coef
        u, v = (self._axes[:2] @ p) / _SCALE_M
        dh_ds = (c[1] + c[3] * v + 2.0 * c[4] * u) / _SCALE_M
        dh_dl = (c[2] + c[3] * u) / _SCALE_M
        n = self._axes.T @ np.array([-dh_ds, -dh_dl, 1.0])
        return n / np.linalg.norm(n)
