"""Multi-vehicle tracking: one Kalman filter (constant velocity, 3-D) per track, Mahalanobis gating,
Hungarian assignment (scipy linear_sum_assignment), birth and death, and an RTS smoother over a finished
track (the paper's KF-smoothed trajectory). The filter is filterpy.kalman.predict / update and the
smoother filterpy's rts_smoother, written out as compiled kernels for this model (`kf_step`, `kf_smooth`:
F and Q of constant velocity and H = [I 0] written out, the Joseph form as filterpy's): through numpy they
ran ~50 times a frame at ~20 us each and cost more than the rest of the tracker. States and smoothed
trajectories agree with filterpy's KalmanFilter and rts_smoother to 1e-9 (tested).

Each detection carries its own time (the mean firing time of its points within the revolution), and
every prediction goes to that time: a vehicle seen early in a sweep and one seen late are each compared
with where their track is at that instant, which removes the rotating sensor's motion skew.

A near side is measured across a heading given before the vehicle's own is known (calib.detection); on a
bend the vehicle is turned from it, and its side lies tan θ times the band's offset along the heading off
the measured point (20-40 cm for a band 2 m ahead, 10° off). The finished track's own velocities say θ,
and `smoothed` moves each measurement back onto the side (near_side_turn).
"""

from __future__ import annotations

import itertools
from collections import deque
from dataclasses import dataclass

import numpy as np
from numba import njit
from scipy.optimize import linear_sum_assignment

from calib.detection import Detections

_BIG = 1e12
_CROSS_SPEED_VAR = 2.0**2  # (m/s)², sideways speed prior of a new track once the road direction is known
# a smoothed track's first and last velocities are a filter's, not a smoother's: on a 300 m bend at 25 m/s the
# first is 0.5° behind the turn (1° on a 100 m bend); the turn's quadratic leaves this many out at each end
TURN_END_SAMPLES = 3
TURN_PASSES = 2  # `_onto_own_heading` from the measured track's velocities, then from the moved track's
TURN_MAX = 0.5  # tan of the largest turn from the given heading that `_onto_own_heading` takes out (27°)


_I3 = np.eye(3)


@njit(cache=True, nogil=True)
def cv_F(dt: float) -> np.ndarray:
    """(6, 6) constant-velocity transition for state [p (3), v (3)], dt seconds."""
    F = np.eye(6)
    for i in range(3):
        F[i, i + 3] = dt
    return F


@njit(cache=True, nogil=True)
def cv_Q(dt: float, accel_var: float) -> np.ndarray:
    """(6, 6) process noise of continuous white acceleration (variance accel_var, (m/s²)²) over dt;
    composes exactly over split intervals, so missed frames need no special case."""
    Q = np.zeros((6, 6))
    for i in range(3):
        Q[i, i] = accel_var * dt**3 / 3
        Q[i, i + 3] = Q[i + 3, i] = accel_var * dt**2 / 2
        Q[i + 3, i + 3] = accel_var * dt
    return Q


@njit(cache=True, nogil=True)
def kf_step(x: np.ndarray, P: np.ndarray, dt: float, accel_var: float, z: np.ndarray, R: np.ndarray):
    """filterpy.kalman.predict(x, P, cv_F(dt), cv_Q(dt, accel_var)), then update(z, R, H = [I 0]) in the
    Joseph form: x (6,), P (6, 6), z (3,) the measured position, R (3, 3) → the posterior (x, P)."""
    q11, q12, q22 = accel_var * dt**3 / 3, accel_var * dt**2 / 2, accel_var * dt
    xp = np.empty(6)
    for i in range(3):
        xp[i] = x[i] + dt * x[i + 3]
        xp[i + 3] = x[i + 3]
    Pp = np.empty((6, 6))  # F P Fᵀ + Q with F = [[I, dt I], [0, I]]
    for i in range(6):
        for j in range(6):
            v = P[i, j]
            if i < 3:
                v += dt * P[i + 3, j]
            if j < 3:
                v += dt * P[i, j + 3] + (dt * dt * P[i + 3, j + 3] if i < 3 else 0.0)
            Pp[i, j] = v
    for i in range(3):
        Pp[i, i] += q11
        Pp[i, i + 3] += q12
        Pp[i + 3, i] += q12
        Pp[i + 3, i + 3] += q22
    S = Pp[:3, :3] + R  # the innovation covariance, inverted by its adjugate
    a, b, c, d, e, f, g, h, k = S[0, 0], S[0, 1], S[0, 2], S[1, 0], S[1, 1], S[1, 2], S[2, 0], S[2, 1], S[2, 2]
    adj = np.array([[e * k - f * h, c * h - b * k, b * f - c * e],
                    [f * g - d * k, a * k - c * g, c * d - a * f],
                    [d * h - e * g, b * g - a * h, a * e - b * d]])
    Si = adj / (a * adj[0, 0] + b * adj[1, 0] + c * adj[2, 0])
    K = np.zeros((6, 3))  # P Hᵀ S⁻¹
    for i in range(6):
        for j in range(3):
            for m in range(3):
                K[i, j] += Pp[i, m] * Si[m, j]
    xn = xp.copy()
    for i in range(6):
        for m in range(3):
            xn[i] += K[i, m] * (z[m] - xp[m])
    A = np.eye(6)  # I - K H
    for i in range(6):
        for j in range(3):
            A[i, j] -= K[i, j]
    AP = np.zeros((6, 6))
    for i in range(6):
        for j in range(6):
            for m in range(6):
                AP[i, j] += A[i, m] * Pp[m, j]
    KR = np.zeros((6, 3))
    for i in range(6):
        for j in range(3):
            for m in range(3):
                KR[i, j] += K[i, m] * R[m, j]
    Pn = np.zeros((6, 6))  # (I - K H) P (I - K H)ᵀ + K R Kᵀ
    for i in range(6):
        for j in range(6):
            v = 0.0
            for m in range(6):
                v += AP[i, m] * A[j, m]
            for m in range(3):
                v += KR[i, m] * K[j, m]
            Pn[i, j] = v
    return xn, Pn


@njit(cache=True, nogil=True)
def kf_smooth(zs: np.ndarray, dts: np.ndarray, P0: np.ndarray, R: np.ndarray, accel_var: float) -> np.ndarray:
    """The constant-velocity filter over measurements zs (n, 3) taken dts (n - 1,) s apart, from
    [zs[0], 0] with covariance P0, then filterpy's rts_smoother over it (the states only): (n, 6)."""
    n = zs.shape[0]
    xs = np.empty((n, 6))
    Ps = np.empty((n, 6, 6))
    xs[0, :3] = zs[0]
    xs[0, 3:] = 0.0
    Ps[0] = P0
    for k in range(1, n):
        xs[k], Ps[k] = kf_step(xs[k - 1], Ps[k - 1], dts[k - 1], accel_var, zs[k], R)
    for k in range(n - 2, -1, -1):  # rts_smoother: P_pred = F P Fᵀ + Q, K = P Fᵀ P_pred⁻¹, x += K (x' − F x)
        F = cv_F(dts[k])
        P_pred = F @ Ps[k] @ F.T + cv_Q(dts[k], accel_var)
        K = Ps[k] @ F.T @ np.linalg.inv(P_pred)
        xs[k] = xs[k] + K @ (xs[k + 1] - F @ xs[k])
        Ps[k] = Ps[k] + K @ (Ps[k + 1] - P_pred) @ K.T
    return xs


def gate_all(X: np.ndarray, P: np.ndarray, t_last: np.ndarray, Z: np.ndarray, t_det: np.ndarray,
             accel_var: float, meas_var: float, gate: float | None = None) -> np.ndarray:
    """(T, M) squared Mahalanobis distances of every track's prediction to every detection, each
    predicted to the detection's own time.

    X : (T, 6) states, P : (T, 6, 6), t_last : (T,) s; Z : (T, M, 3) the measurement each track would use;
    t_det : (M,) s. gate : pairs certainly beyond it (|innovation|² > 2 gate trace(S), while the distance
    is ≥ |innovation|² / trace(S)) get inf without a solve; the others are computed as without it.
    """
    dt = t_det[None, :] - t_last[:, None]  # (T, M)
    pred = X[:, None, :3] + dt[..., None] * X[:, None, 3:]
    Ppp, Ppv, Pvv = P[:, :3, :3], P[:, :3, 3:], P[:, 3:, 3:]
    S = (
        Ppp[:, None]
        + dt[..., None, None] * (Ppv + Ppv.transpose(0, 2, 1))[:, None]
        + (dt**2)[..., None, None] * Pvv[:, None]
        + (accel_var * np.abs(dt) ** 3 / 3 + meas_var)[..., None, None] * _I3
    )
    innov = Z - pred
    if gate is None:
        return np.einsum("tmi,tmi->tm", innov, np.linalg.solve(S, innov[..., None])[..., 0])
    d2 = np.full(dt.shape, np.inf)
    near = np.einsum("tmi,tmi->tm", innov, innov) <= 2.0 * gate * np.trace(S, axis1=2, axis2=3)
    d_in = innov[near]
    d2[near] = np.einsum("ki,ki->k", d_in, np.linalg.solve(S[near], d_in[..., None])[..., 0])
    return d2


@dataclass(frozen=True)
class FinishedTrack:
    """A track that ended. positions : (m, 3) float64 RTS-smoothed, sensor frame, metres; times : (m,) s."""

    track_id: int
    positions: np.ndarray
    velocities: np.ndarray
    times: np.ndarray
    mode: str  # "nearest" (bootstrap tracked point) or "near_side"
    gen: int  # generation of the X estimate it was tracked with (DirectionStats)


class Track:
    def __init__(self, track_id: int, z: np.ndarray, t: float, mode: str, params,
                 u: np.ndarray | None = None, truncated: bool = False, gen: int = 0, side=None) -> None:
        self.id = track_id
        self.mode = mode
        self.gen = gen
        self.x = np.concatenate([z, np.zeros(3)])  # (6,) state [p, v], sensor frame, m and m/s
        self.P = np.diag([params.meas_sigma_m**2] * 3 + [params.init_speed_sigma_mps**2] * 3)  # (6, 6)
        if u is not None:  # vehicles move along the road: a wide speed prior along u only
            along = np.outer(u, u)
            self.P[3:, 3:] = params.init_speed_sigma_mps**2 * along + _CROSS_SPEED_VAR * (np.eye(3) - along)
        self.R = np.eye(3) * params.meas_sigma_m**2  # (3, 3) measurement noise, m²
        self.t = t
        self.hits = 1
        self.misses = 0
        self.params = params
        self.P0 = self.P.copy()
        n = params.max_track_steps
        self.zs: deque = deque([np.asarray(z, float).copy()], maxlen=n)  # measurements (bounded)
        self.ts: deque = deque([t], maxlen=n)
        self.cut: deque = deque([truncated], maxlen=n)  # the field of view or a nearer object cut the vehicle
        # (heading (3,), across (3,), band's along offset m) each near side was measured with, or None
        self.sides: deque = deque([side], maxlen=n)

    def update(self, z: np.ndarray, t: float, accel_var: float, truncated: bool = False, side=None) -> None:
        dt = max(t - self.t, 0.0)
        self.x, self.P = kf_step(self.x, self.P, dt, accel_var, np.asarray(z, np.float64), self.R)
        self.t = t
        self.hits += 1
        self.misses = 0
        self.zs.append(np.asarray(z, float).copy())
        self.ts.append(t)
        self.cut.append(truncated)
        self.sides.append(side)

    def smoothed(self) -> FinishedTrack:
        """The track's measurements, off-side ones dropped (`near_side_inliers`), filtered again with the
        same constant-velocity KalmanFilter and RTS-smoothed; with near_side_turn, near sides moved onto
        the vehicle's own heading (`_onto_own_heading`) and smoothed again, where every kept measurement
        carries the heading it was measured across (else the track stays as measured)."""
        zs, ts, sides = np.array(self.zs), np.array(self.ts), list(self.sides)
        whole = ~np.array(self.cut)
        if np.count_nonzero(whole) >= 3:
            zs, ts, sides = zs[whole], ts[whole], [e for e, w in zip(sides, whole) if w]
        keep = near_side_inliers(zs, curved=self.params.near_side_curved)
        zs, ts, sides = zs[keep], ts[keep], [e for e, k in zip(sides, keep) if k]
        dts = np.maximum(np.diff(ts), 0.0)
        accel_var = self.params.accel_sigma_mps2**2
        xs = kf_smooth(np.ascontiguousarray(zs, np.float64), dts, self.P0, self.R, accel_var)
        if self.params.near_side_turn and zs.shape[0] >= 5 and all(e is not None for e in sides):
            # the measured track turns with its error (d/ds of along · tan θ: a · κ, 1.1° for a band 2 m
            # ahead on a 100 m bend), so θ is taken again from the moved track's velocities
            for _ in range(TURN_PASSES):
                moved = _onto_own_heading(zs, ts, xs[:, 3:], sides)
                if moved is None:
                    break
                xs = kf_smooth(moved, dts, self.P0, self.R, accel_var)
        return FinishedTrack(self.id, xs[:, :3], xs[:, 3:], ts, self.mode, self.gen)


def _onto_own_heading(zs: np.ndarray, ts: np.ndarray, vs: np.ndarray, sides: list) -> np.ndarray | None:
    """zs (m, 3) near-side measurements at times ts (m,) moved onto the vehicle's own heading, or None with
    fewer than 5 moving velocities vs (m, 3). Each was measured across a heading given (the bootstrap's X, or
    the road model's local tangent, which early fits miss by degrees at their window's ends) from its band
    of side points, `along` metres from the point along that heading (sides: (heading, across, along) each):
    a vehicle turned by θ from that heading has its side tan θ · along off the band at the point. θ is the
    track's velocity against the heading, as a quadratic in time (a smooth turn; one velocity is tenths of
    a degree noisy)."""
    U = np.array([e[0] for e in sides])
    W = np.array([e[1] for e in sides])
    a = np.array([e[2] for e in sides])
    vu = np.einsum("ij,ij->i", vs, U)
    vw = np.einsum("ij,ij->i", vs, W)
    moving = np.abs(vu) >= 1.0
    if moving.size >= 5 + 2 * TURN_END_SAMPLES:
        moving[:TURN_END_SAMPLES] = moving[-TURN_END_SAMPLES:] = False  # the smoother's ends lag the turn
    if np.count_nonzero(moving) < 5:
        return None
    tan_turn = np.clip(vw[moving] / vu[moving], -TURN_MAX, TURN_MAX)
    t0 = ts[moving].mean()
    fit = np.polyval(np.polyfit(ts[moving] - t0, tan_turn, 2), ts - t0)
    return np.ascontiguousarray(zs - (np.clip(fit, -TURN_MAX, TURN_MAX) * a)[:, None] * W, np.float64)


def near_side_inliers(zs: np.ndarray, iterations: int = 3, curved: bool = False) -> np.ndarray:
    """(m,) bool: measurements on the track's near-side line.

    When a frame samples no point of a vehicle's near side (far away, sparse columns), its tracked point
    falls on the front/rear face or the roof: always farther from the sensor, never nearer. So the line is
    fitted to the lower envelope: measurements farther out than median + 2 robust sigmas (+1 cm) of the
    outward residuals are dropped, three times.
    zs : (m, 3) float64 tracked points, sensor frame, metres; curved : residuals from a quadratic along
    the track instead of its line (needs ≥ 5 measurements).
    """
    keep = np.ones(zs.shape[0], bool)
    if zs.shape[0] < 5:
        return keep
    for _ in range(iterations):
        q = zs[keep]
        c = q.mean(axis=0)
        u = np.linalg.svd(q - c, full_matrices=False)[2][0]
        rel = zs - c
        off = rel - np.outer(rel @ u, u)
        w = c - (c @ u) * u  # from the sensor's foot towards the line
        w = w / max(np.linalg.norm(w), 1e-9)
        r = off @ w  # outward distance from the line, metres
        if curved:
            # a vehicle on a bend drives an arc: the outward residual is from the quadratic through the
            # kept measurements, not from their chord (which would drop a bend's ends or its middle)
            a = rel @ u
            r = r - np.polyval(np.polyfit(a[keep], r[keep], 2), a)
        med = np.median(r[keep])
        sig = 1.4826 * np.median(np.abs(r[keep] - med))
        new = r <= med + 2.0 * sig + 0.01
        if np.count_nonzero(new) < 3 or np.array_equal(new, keep):
            break
        keep = new
    return keep


def _side(dets: Detections, j: int):
    """(heading, across, along offset) detection j's near side was measured with, or None."""
    if dets.side_along is None:
        return None
    return dets.side_heading[j], dets.side_across[j], float(dets.side_along[j])


class Tracker:
    """Live tracks; `step` once per frame."""

    def __init__(self, params) -> None:
        self.p = params
        self.accel_var = params.accel_sigma_mps2**2
        self.tracks: list[Track] = []
        self._ids = itertools.count()

    def clear(self) -> None:
        """Drop every live track without finishing it (their data straddle a mount change)."""
        self.tracks = []

    def step(self, dets: Detections, stamp: float, u: np.ndarray | None = None, gen: int = 0
             ) -> list[FinishedTrack]:
        """Associate this frame's detections, update, birth, death. Returns the tracks that finished
        (confirmed ones only), smoothed. u : (3,) current travel direction, or None; gen : its generation."""
        t_det = stamp + dets.t_rel
        m = dets.count
        feats = {"nearest": dets.nearest, "near_side": dets.near_side}
        # cost: squared Mahalanobis distance of each track's own tracked point to each detection
        cost = np.full((len(self.tracks), m), _BIG)
        if m and self.tracks:
            X = np.array([trk.x for trk in self.tracks])
            P = np.array([trk.P for trk in self.tracks])
            t_last = np.array([trk.t for trk in self.tracks])
            side = np.array([trk.mode == "near_side" and dets.near_side is not None for trk in self.tracks])
            Z = np.where(side[:, None, None], (dets.near_side if dets.near_side is not None
                                               else dets.nearest)[None], dets.nearest[None])
            d2 = gate_all(X, P, t_last, Z, t_det, self.accel_var, self.p.meas_sigma_m**2, self.p.gate_chi2)
            cost = np.where(d2 <= self.p.gate_chi2, d2, _BIG)
        matched_trk, matched_det = set(), set()
        if cost.size:
            rows, cols = linear_sum_assignment(cost)
            for i, j in zip(rows, cols):
                if cost[i, j] < _BIG:
                    trk = self.tracks[i]
                    z = feats[trk.mode] if feats[trk.mode] is not None else dets.nearest
                    trk.update(z[j], float(t_det[j]), self.accel_var, bool(dets.truncated[j]),
                               _side(dets, j) if trk.mode == "near_side" else None)
                    matched_trk.add(i)
                    matched_det.add(j)
        # death: too many frames without a detection
        finished, alive = [], []
        for i, trk in enumerate(self.tracks):
            if i not in matched_trk:
                trk.misses += 1
            if trk.misses > self.p.max_misses:
                if trk.hits >= self.p.min_hits:
                    finished.append(trk.smoothed())
            else:
                alive.append(trk)
        # birth: every unmatched detection; the near-side point once a travel direction is known
        mode = "near_side" if dets.near_side is not None else "nearest"
        for j in range(m):
            if j not in matched_det:
                z = feats[mode][j]
                alive.append(Track(next(self._ids), z, float(t_det[j]), mode, self.p, u, bool(dets.truncated[j]),
                                   gen if mode == "near_side" else 0,
                                   _side(dets, j) if mode == "near_side" else None))
        self.tracks = alive
        return finished

    def confirmed(self) -> tuple[np.ndarray, np.ndarray]:
        """(ids (t,) int64, positions (t, 3) float64) of confirmed live tracks."""
        live = [t for t in self.tracks if t.hits >= self.p.min_hits]
        if not live:
            return np.zeros(0, np.int64), np.zeros((0, 3))
        return np.array([t.id for t in live], np.int64), np.array([t.x[:3] for t in live])
