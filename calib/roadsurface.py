"""The surface of the carriageway under the traffic, as a polynomial height field, and its normal at the
reference lane's station (the centreline calibrator's Z).

A plane over the road model's window is the road's mean tilt there, not its normal at the station: a
banking run-in twists the surface (cross slope linear along the road: an s·l term), a crest or a sag bends
it (s²). So the surface is a height field h(s, l) = a + b s + e s² + f s³ + l q(s) over the road plane, in
a frame (s along the road model's tangent, l across, h along the ground normal) frozen when the surface
starts (the estimate moves by fractions of a degree after that, which the terms absorb). No l² term: the
band under the traffic is a few metres wide, where a cross-section curvature is not measurable and would
only take up the kerb. Its least-squares normal equations are running sums (bounded state), and the
normal is the gradient's at the reference point.

The cross slope q(s) = c + d s + g s² + k s³ is a cubic: where a run-off starts or ends in the blind zone
under the sensor (no ground seen within ~20 m of a 6 m pole's station), it is constant on one side and
linear on the other, and a line through both sides reads their mean at the station (0.4° off, 11 m into a
6 % bank's 60 m run-off); a cubic meets both sides' value and slope (a Hermite interpolant: a third to a tenth
of that error, as the run-off starts 7 m past or 11 m before the station). The section turns about its own
line, not about the sensor's foot (l = 0), so the grade at l = 0 changes with q too: the s³ term. s², s³ and
the cubic's terms are kept only where the points show them (|t| > T_ENTER) and where they leave the cross
slope measurable (`_separable`).

A run-off is linear between constant slopes, so where each side's own line (plane and twist) is measured
and the two meet in the blind zone, the run-off's start lies there and the station's cross slope is the line
of its own side (`_knot_side`); the cubic only approximates that kink (0.16-0.36° off as the run-off starts
0-7 m past the station).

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
T_ENTER = 4.0  # |t| a twist, bend or cubic term needs to stay in the surface
_COLS = 8
_CUBIC = [5, 6, 7]  # the cross slope's s² and s³ terms, and the grade's s³ that comes with them
# the cubic terms may cost the cross slope this factor in variance: ground 20-30 m before and after the
# station (an OS1-64 on a 6 m pole) costs 21, ground in one ring 1 m wide (a 12 m pole) 1600
CUBIC_INFLATION = 30.0
KNOT_SIGMAS = 4.0  # the sides' cross-slope lines differ (at the station, or in slope) beyond this: a knot
KNOT_MIN_POINTS = 200  # ground points each side needs before its own line is judged
KNOT_INFLATION = 10.0  # `_side_separable`: a side's grade may cost its cross slope this factor in variance


def _monomials(s: np.ndarray, l: np.ndarray) -> np.ndarray:
    """(n, 8) columns 1, s, l, s·l, s², l·s², l·s³, s³ of road-plane coordinates scaled by 1/_SCALE_M."""
    u, v = s / _SCALE_M, l / _SCALE_M
    u2 = u * u
    return np.column_stack([np.ones_like(u), u, v, u * v, u2, v * u2, v * u2 * u, u2 * u])


def _gradient_rows(u: float, v: float) -> np.ndarray:
    """(2, 8) d/ds and d/dl of each column at scaled (u, v), per metre."""
    return np.array([[0.0, 1.0, 0.0, v, 2.0 * u, 2.0 * u * v, 3.0 * u * u * v, 3.0 * u * u],
                     [0.0, 0.0, 1.0, u, 0.0, u * u, u ** 3, 0.0]]) / _SCALE_M


def _least_squares(M: np.ndarray, b: np.ndarray, zz: float, n: int) -> tuple[np.ndarray, np.ndarray] | None:
    """(coef, cov) of the normal equations M coef = b over n points whose heights square-sum to zz: the
    covariance from the residual variance; None where M is singular (condition beyond 1e12)."""
    if np.linalg.cond(M) > 1e12:
        return None
    c = np.linalg.solve(M, b)
    sse = max(zz - 2.0 * c @ b + c @ M @ c, 0.0)
    return c, np.linalg.inv(M) * sse / max(n - c.size, 1)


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
        # running normal equations per side of the station (0: s < 0, 1: s >= 0); the surface's are their sum
        self._n = np.zeros(2, dtype=np.int64)
        self._ata = np.zeros((2, _COLS, _COLS))
        self._atz = np.zeros((2, _COLS))
        self._zz = np.zeros(2)
        self._inner_u = np.full(2, np.inf)  # the nearest |u| each side's ground was seen at (the blind zone)
        self._coef: np.ndarray | None = None
        self._cov: np.ndarray | None = None  # (8, 8) the coefficients' covariance (0 off the kept terms)
        self._cross: tuple[np.ndarray, np.ndarray] | None = None  # (coef, cov) of the side whose line holds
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
        q = points[(np.abs(h) < self.height_m) & (np.abs(s) <= window_m)]
        lat = fit.offset(q)  # (the shape's offset is the costly test: on the window's points only)
        q = q[(lat >= band[0]) & (lat <= band[1])]
        if q.shape[0] < 10:
            return
        if self._axes is None:
            self._axes = np.vstack([fit.x, fit.y, cross3(fit.x, fit.y)])
        r = q @ self._axes.T
        # across the road along the road's normal, not along l: a banked bend's height is its cross slope
        # times the distance from the lanes' curves, which l overstates by 1 / cos φ where the road runs
        # at φ to the frame's x (l κ² s² / 2 on a bend), and the plane's terms read that as a cross slope
        # a few tenths of a percent shallow (a 6 % bank on a 300 m bend: 0.01-0.02° of roll). l cos φ is
        # that distance but for terms in s alone, which the grade's take up
        r[:, 1] *= np.abs(fit.heading(q) @ self._axes[0])
        if self._coef is not None:
            near = np.abs(r[:, 2] - _monomials(r[:, 0], r[:, 1]) @ self._coef) < self.gate_m
            # a surface that most of the carriageway's points miss is wrong (an early frame's plane was
            # not the road): frames in a row like that start it again
            self._missed = self._missed + 1 if np.count_nonzero(near) < 0.5 * near.size else 0
            if self._missed >= 3:
                self.reset()
                return
            q, r = q[near], r[near]
        else:
            plane = ransac_plane(q, 50, self.inlier_m, 45.0, self.rng)
            if plane is None:
                return
            q, r = q[plane.inliers], r[plane.inliers]
        if q.shape[0] < 3:
            return
        A = _monomials(r[:, 0], r[:, 1])
        for side, m in enumerate((r[:, 0] < 0.0, r[:, 0] >= 0.0)):
            if m.any():
                self._ata[side] += A[m].T @ A[m]
                self._atz[side] += A[m].T @ r[m, 2]
                self._zz[side] += float(r[m, 2] @ r[m, 2])
                self._n[side] += int(np.count_nonzero(m))
                self._inner_u[side] = min(self._inner_u[side], float(np.min(np.abs(A[m, 1]))))
        if self._n.sum() >= self.min_points:
            self._coef, self._cov = self._solve()
            self._cross = self._knot_side()

    def _solve(self) -> tuple[np.ndarray | None, np.ndarray | None]:
        """(coefficients (8,), their covariance (8, 8)), the kept ones' from the residual variance: the plane
        terms always; the twist (s·l), bend (s²) and cubic terms only where the points show them
        (|t| > T_ENTER): ground seen on one side of the station only (a pitched mount) would otherwise
        extrapolate range noise into the normal at the station. The cubic only beside a twist: a cross
        slope that does not change along the road has no run-off to bend (on a crest, thousands of points
        made its terms 'significant' on the profile's misfit, and the roll moved 0.05°)."""
        terms = [0, 1, 2, 3] + ([4] if self._bend_separable() else [])
        fit = self._fit_terms(terms)
        if fit is None:
            return self._coef, self._cov
        if 3 in fit[2] and self._separable(terms, terms + _CUBIC, CUBIC_INFLATION):
            fit = self._fit_terms(terms + _CUBIC) or fit  # every term judged again beside the cubic's
        return fit[0], fit[1]

    def _fit_terms(self, terms: list[int]) -> tuple[np.ndarray, np.ndarray, list[int]] | None:
        """(coef (8,), cov (8, 8), kept terms) of the least squares on `terms`, the weak ones (|t| < T_ENTER
        among the twist, bend and cubic) left out one at a time, the weakest first; None if singular."""
        ata, atz = self._ata.sum(axis=0), self._atz.sum(axis=0)
        zz, n = float(self._zz.sum()), int(self._n.sum())
        terms = list(terms)
        while True:
            fit = _least_squares(ata[np.ix_(terms, terms)], atz[terms], zz, n)
            if fit is None:
                return None
            c, cov = fit
            t = np.abs(c) / np.maximum(np.sqrt(np.diag(cov)), 1e-300)
            weak = [(t[i], k) for i, k in enumerate(terms) if k >= 3 and t[i] < T_ENTER]
            if not weak:
                coef, full = np.zeros(_COLS), np.zeros((_COLS, _COLS))
                coef[terms] = c
                full[np.ix_(terms, terms)] = cov
                return coef, full, terms
            terms.remove(min(weak)[1])

    def _bend_separable(self) -> bool:
        """Whether the bend term (s²) leaves the cross slope measurable: it may not inflate the cross slope's
        variance more than tenfold (ground seen only near |s| = 23 m from a 12 m pole makes s² a constant
        that trades with the intercept and the cross slope, and the roll follows it)."""
        return self._separable([0, 1, 2], [0, 1, 2, 4], 10.0)

    def _separable(self, terms: list[int], more: list[int], inflation: float) -> bool:
        """Whether the columns `more` (a superset of `terms`, whose third is the cross slope l) leave the
        cross slope measurable: at most `inflation` times its variance with `terms` alone."""
        A = self._ata.sum(axis=0)
        if np.linalg.cond(A[np.ix_(more, more)]) > 1e12:
            return False
        var = np.linalg.inv(A[np.ix_(terms, terms)])[2, 2]
        var_more = np.linalg.inv(A[np.ix_(more, more)])[2, 2]
        return bool(var_more <= inflation * var)

    def _knot_side(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(coef, cov) holding the cross-slope line of the station's side of a run-off's knot (terms l and
        s·l), where a run-off starts or ends in the blind zone: each side of the station has its own plane
        and twist, sharing the surface's bend (s², a crest's curvature: left out, it leaks into each side's
        cross slope through the rings, where l and s² go together: 0.27° of roll on a 100 m crest). Two lines
        that differ (in value at the station or in slope, beyond KNOT_SIGMAS) and meet between the sides'
        nearest ground are one piecewise-linear cross slope with its knot there (a run-off is linear
        between constant slopes), so the station takes the line of its own side of the knot. None where
        the sides agree, or where their lines meet outside the blind zone (a whole run-off hidden in it:
        the cubic's interpolation stands)."""
        if min(self._n) < KNOT_MIN_POINTS or not all(self._side_separable(side) for side in (0, 1)):
            return None
        shared = [4] if self._coef is not None and self._coef[4] != 0.0 else []
        own = [0, 1, 2, 3]
        k = len(shared)
        M = np.zeros((k + 8, k + 8))
        rhs = np.zeros(k + 8)
        M[:k, :k] = self._ata.sum(axis=0)[np.ix_(shared, shared)]
        rhs[:k] = self._atz.sum(axis=0)[shared]
        for side in (0, 1):
            b = slice(k + 4 * side, k + 4 * side + 4)
            M[b, b] = self._ata[side][np.ix_(own, own)]
            M[:k, b] = self._ata[side][np.ix_(shared, own)]
            M[b, :k] = M[:k, b].T
            rhs[b] = self._atz[side][own]
        fit = _least_squares(M, rhs, float(self._zz.sum()), int(self._n.sum()))
        if fit is None:
            return None
        c, cov = fit
        lines = [(k + 4 * side + 2, k + 4 * side + 3) for side in (0, 1)]  # (l, s·l) of each side
        (cl, dl), (cr, dr) = lines
        apart = [abs(c[a] - c[b]) > KNOT_SIGMAS * np.sqrt(cov[a, a] + cov[b, b] - 2.0 * cov[a, b])
                 for a, b in ((cl, cr), (dl, dr))]
        if not any(apart) or c[dl] == c[dr]:
            return None  # one line through both sides (the surface's own fit reads it with less noise)
        knot_u = (c[cr] - c[cl]) / (c[dl] - c[dr])  # where the two lines c + d u meet
        if not -self._inner_u[0] <= knot_u <= self._inner_u[1]:
            return None
        at = list(lines[0] if knot_u > 0.0 else lines[1])
        coef, full = np.zeros(_COLS), np.zeros((_COLS, _COLS))
        coef[[2, 3]] = c[at]
        full[np.ix_([2, 3], [2, 3])] = cov[np.ix_(at, at)]
        return coef, full

    def _side_separable(self, side: int) -> bool:
        """Whether a side's ground separates its cross slope from its grade: the cross slope at the side's
        middle (along the road) may cost at most KNOT_INFLATION times its variance with no grade or twist in.
        Ground in one ring (|s| 21-24 m from a Pandar64 on a 12 m pole) ties l to s, s² + l² = r²: a grade is
        then a cross slope (inflation 730, against 1.0-1.1 for ground 15-30 m out), and a side's line came
        out 36° across."""
        A = self._ata[side]
        own = [0, 1, 2, 3]
        M = A[np.ix_(own, own)]
        if A[0, 0] <= 0.0 or np.linalg.cond(M) > 1e12:
            return False
        mid = np.array([0.0, 0.0, 1.0, A[0, 1] / A[0, 0]])  # d/dl at the side's mean u
        var = mid @ np.linalg.inv(M) @ mid
        return bool(var <= KNOT_INFLATION * np.linalg.inv(A[np.ix_([0, 2], [0, 2])])[1, 1])

    def normal_sigma_deg(self, p: np.ndarray) -> float:
        """1-sigma of `normal_at(p)`, degrees, p (3,) sensor frame: from the fit's residual variance, both
        slopes at p (0.0 before the surface is ready)."""
        if self._coef is None:
            return 0.0
        u, v = (self._axes[:2] @ p) / _SCALE_M
        rows = _gradient_rows(u, v)
        var = np.diag(rows @ self._cov @ rows.T).copy()
        if self._cross is not None:  # the cross slope is its side's line
            var[1] = rows[1] @ self._cross[1] @ rows[1]
        return float(np.degrees(np.sqrt(max(var.sum(), 0.0))))

    def normal_at(self, p: np.ndarray) -> np.ndarray | None:
        """(3,) unit upward normal of the surface above the sensor-frame point p (3,), or None before the
        surface is ready."""
        if self._coef is None:
            return None
        u, v = (self._axes[:2] @ p) / _SCALE_M
        rows = _gradient_rows(u, v)
        dh_ds, dh_dl = rows @ self._coef
        if self._cross is not None:
            dh_dl = rows[1] @ self._cross[0]
        n = self._axes.T @ np.array([-dh_ds, -dh_dl, 1.0])
        return n / np.linalg.norm(n)
